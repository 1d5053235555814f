"""The DreamX-Phi world model in PyTorch on diffusers' Wan2.2 components (no ROS imports).

Modules (import what you need; this package file imports nothing heavy):
- `model.config`: frozen dataclass configs and the presets `tiny`, `sim-small`, `wan2.2-ti2v-5b`.
- `model.actions`: the action representation (eq. 1-2) and the horizon alignment, float64 NumPy.
- `model.prope`: the PRoPE action branch (eq. 3-4) and `ActionInputs`.
- `model.transformer`: `DreamXTransformer` (Wan2.2 + branches), `ti2v_timesteps`.
- `model.depth`: the auxiliary depth branch (section 3.3).
- `model.text`, `model.vae`: pluggable text encoders; AutoencoderKLWan helpers.
- `model.sampler`: teacher (N-step, shifted) and student (fixed 4-step) flow-matching samplers.
- `model.checkpoint`: safetensors checkpoints and the diffusers-format Wan2.2 loader.
- `model.predictor`: `Predictor` (from_checkpoint, predict, predict_many).
- `model.errors`: `ModelError` and its subclasses.

Equation and section numbers cite the paper's Method as DESIGN.md does: its equations counted from
the end-effector pose (eq. 1) to the total DMD objective (eq. 12), and its Method as section 3.
The compiled paper numbers each equation one higher (it also numbers the overview's
p(x_1:T | x_0, a_1:T, c)) and the Method section 4 (Data Curation is section 3): eq. 7 here, the
mask weighting, is its eq. 8.
"""
