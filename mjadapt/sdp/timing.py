"""Inclusive timers wrapped around named functions for the duration of a block.

The bottom layer's own measuring tool: ``python -m mjadapt.sdp.scaling`` times the
programs' components with it, and ``mjadapt.profile`` wraps the whole per-step loop
with the same machinery (it lists more components; the SDP ones are here).
"""
from __future__ import annotations

import contextlib
import functools
import importlib
import time
from collections import defaultdict

# (label, module, attribute path). Names a module imports (`from .bounds import
# preactivation_bounds`) are wrapped where they are imported, i.e. where they are called.
SDP_COMPONENTS = [
    ("program build (per new stability pattern)", "mjadapt.sdp.solve", "ProgramCache.build"),
    ("cvxpy compile (first solve of a program)", "mjadapt.sdp.solve", "Compiled._compile"),
    ("interval bounds", "mjadapt.sdp.theorem1", "preactivation_bounds"),
    ("interval bounds", "mjadapt.sdp.lifted", "preactivation_bounds"),
    ("interval bounds", "mjadapt.sdp.certificate", "preactivation_bounds"),
    ("parameter update (offsets, QC coefficients, Q_s)", "mjadapt.sdp.quadratic", "Lift.offsets"),
    ("parameter update (offsets, QC coefficients, Q_s)", "mjadapt.sdp.quadratic", "ReluQC.update"),
    ("parameter update (offsets, QC coefficients, Q_s)", "mjadapt.sdp.quadratic", "OutputForm.update"),
    ("parameter update (offsets, QC coefficients, Q_s)", "mjadapt.sdp.theorem1", "state_qc"),
    ("parameter update (offsets, QC coefficients, Q_s)", "mjadapt.sdp.lifted", "state_qc"),
    ("parameter update (offsets, QC coefficients, Q_s)", "mjadapt.sdp.certificate", "state_qc"),
    ("cone data: apply_parameters + CSC", "mjadapt.sdp.solve", "Compiled._data"),
    ("direct program assembly (numpy -> Clarabel data)", "mjadapt.sdp.theorem1", "_DirectTheorem1.build"),
    ("direct program assembly (numpy -> Clarabel data)", "mjadapt.sdp.direct", "ConeProgram.data"),
    ("Clarabel (setup + solve)", "mjadapt.sdp.solve", "Compiled._solve"),
    ("Clarabel (setup + solve)", "mjadapt.sdp.direct", "SolverCache.solve"),
    ("Clarabel (setup + solve)", "mjadapt.sdp.direct", "_clarabel"),
    ("lifted direct program (assembly + Clarabel)", "mjadapt.sdp.lifted", "_DirectProgram.solve"),
    ("extraction (x -> variables)", "mjadapt.sdp.solve", "Compiled._extract"),
    ("certificate a-posteriori check", "mjadapt.sdp.lemma2", "LemmaPiece.violation"),
    ("certificate total (Lemma 2)", "mjadapt.sdp.certificate", "ReachCertifier.certify"),
]


class Timers:
    """Inclusive wall (ms) and process CPU (cpu_ms) time per label."""

    def __init__(self):
        self.ms = defaultdict(float)
        self.cpu_ms = defaultdict(float)
        self.cpu_samples = defaultdict(list)
        self.calls = defaultdict(int)

    def wrap(self, label, fn):
        @functools.wraps(fn)
        def timed(*args, **kwargs):
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                self.ms[label] += 1e3 * (time.perf_counter() - t0)
                cpu = 1e3 * (time.process_time() - c0)
                self.cpu_ms[label] += cpu
                self.cpu_samples[label].append(cpu)
                self.calls[label] += 1
        return timed

    def reset(self):
        self.ms.clear()
        self.cpu_ms.clear()
        self.cpu_samples.clear()
        self.calls.clear()


@contextlib.contextmanager
def instrumented(timers: Timers, components=SDP_COMPONENTS):
    """Wrap every (label, module, attribute) of ``components`` that exists here; undo on exit."""
    undo = []
    for label, mod_name, path in components:
        try:
            owner = importlib.import_module(mod_name)
        except ImportError:
            continue
        *parents, attr = path.split(".")
        for p in parents:
            owner = getattr(owner, p, None)
        if owner is None or attr not in vars(owner):
            continue
        orig = vars(owner)[attr]
        setattr(owner, attr, timers.wrap(label, orig))
        undo.append((owner, attr, orig))
    try:
        yield timers
    finally:
        for owner, attr, orig in reversed(undo):
            setattr(owner, attr, orig)
