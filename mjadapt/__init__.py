"""mjadapt: a MuJoCo benchmark for adapting a trained policy to a shifted deployment.

Implements "Convex Optimization-based Policy Adaptation to Compensate for
Distributional Shifts" (Hashemi, Ruths, Deshmukh, CDC 2023) with analytic
training models, MuJoCo deployment variants, learned surrogates and adapters.
"""

import os

os.environ.setdefault("MUJOCO_GL", "disable")  # no display needed; silences GLFW

from mjadapt import threads as _threads  # noqa: E402

_threads.set_env_defaults()  # BLAS thread variables, before numpy loads (see mjadapt.threads)

__version__ = "0.2.0"

try:  # gymnasium.make("mjadapt/car-deploy-v0"): registration reads only the task files
    from mjadapt.gym import register_all as _register_gym

    _register_gym()
except ImportError:  # gymnasium is optional at import time
    pass
