"""Introspection: targets, metrics and the introspection model."""
