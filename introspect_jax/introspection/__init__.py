"""Introspection: targets, dataset, model, metrics, training, composed steps, the online model.

``introspect_jax.introspection.Introspector`` is the online introspector
(:mod:`introspect_jax.introspection.online`), imported on first use.
"""


def __getattr__(name):
    if name == "Introspector":
        from introspect_jax.introspection.online import Introspector

        return Introspector
    raise AttributeError(f"module 'introspect_jax.introspection' has no attribute {name!r}")
