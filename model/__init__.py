"""The DreamX-Phi world model in PyTorch on diffusers' Wan2.2 components (no ROS imports)."""
