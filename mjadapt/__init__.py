"""mjadapt: a MuJoCo benchmark for adapting a trained policy to a shifted deployment.

Implements "Convex Optimization-based Policy Adaptation to Compensate for
Distributional Shifts" (Hashemi, Ruths, Deshmukh, CDC 2023) with analytic
training models, MuJoCo deployment variants, learned surrogates and adapters.
"""

import os

os.environ.setdefault("MUJOCO_GL", "disable")  # no display needed; silences GLFW

__version__ = "0.1.0"
