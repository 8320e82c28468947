"""introspect_jax: introspective perception in JAX (Daftry et al., "Introspective Perception:
Learning to Predict Failures in Vision Systems").

Layers, bottom up (each imports only the ones below it; the contract is in ``pyproject.toml``):

1. ``configs`` (typed configs, presets), ``parallel`` (mesh, shardings, processes),
   ``artifacts`` (msgpack + JSON files), ``image`` (grey, area resize), ``geometry``;
2. ``flow`` (TV-L1, codec, stacking), ``models`` (two-stack AlexNet, regressor, depth CNN),
   ``train`` (state, optimiser, steps, checkpoints, loop), independent of each other;
3. ``data`` (sequences and formats, videos, splits, stereo, flow store, action clips);
4. ``world`` (simulated forest), ``vo`` (direct VO), ``planning`` (library, labels, control);
5. ``perception`` (the systems under test behind one interface);
6. ``introspection`` (targets, dataset, model, metrics, the online introspector);
7. ``sim`` (closed-loop flight);
8. ``runs`` (one module per entry point), then ``cli`` (the scripts' shared flags).

Import the subpackage you need; this module imports nothing heavy.
"""

__version__ = "0.1.0"
