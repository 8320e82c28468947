"""introspect_jax: introspective perception in JAX (Daftry et al., "Introspective Perception:
Learning to Predict Failures in Vision Systems").

Subpackages: ``models`` (two-stack AlexNet, weights), ``train`` (state, steps, checkpoints,
loop), ``data`` (sequences, dataset readers, built-in data), ``geometry`` (Lie groups, camera),
``vo`` (direct visual odometry), ``flow`` (TV-L1, stacking, flow store), ``world`` (procedural
forest, renderer, camera effects), ``planning`` (trajectory library, collision labels,
control), ``introspection`` (targets). Import the subpackage you need; this module imports
nothing heavy.
"""

__version__ = "0.1.0"
