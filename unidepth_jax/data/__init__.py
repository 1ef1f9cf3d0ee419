"""Training and evaluation data (NumPy; no JAX needed). See README.md in this folder.

Modules: `config` (every knob), `synthetic` (built-in ray-cast rooms and streets), `readers`
(folder, NYUv2, KITTI), `augment` (paired views), `resample` and `view_geometry` (exact crops, K
updates, view-to-view mapping), `shapes` (per-step network shape), `pipeline` (Grain
training iterator, eval batches).
"""
