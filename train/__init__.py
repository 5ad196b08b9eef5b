"""train package."""

import heracles_jax  # noqa: F401,E402  (first: quiets mujoco.mjx's import-time warp messages, sets up XLA on CPU)
