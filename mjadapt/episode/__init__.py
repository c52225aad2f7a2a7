"""One method's episode: the per-step loop, the certification of each step, the metrics.

loop.py      run_method: decide, certify, apply, propagate the state set; emits records
records.py   StepRecord / Event / EpisodeEnd (what observers get), Observer, Trace
trace.py     TraceBuilder: the observer that accumulates a Trace and its truth checks
display.py   RecordingObserver: the observer that drives a mjadapt.recording.Recorder
certify.py   Lemma 2 for the applied action and its checks; the H-step certificates
metrics.py   metrics / truth_metrics / smoothness of a Trace (docs/design.md §2)
"""

from mjadapt.episode.certify import TIGHTNESS_SAMPLES, HorizonReach, StepCertifier, certify_step
from mjadapt.episode.display import RecordingObserver
from mjadapt.episode.loop import run_method
from mjadapt.episode.metrics import (SATURATION_TOLERANCE, STEP_STATS, error_scale,
                                     metrics, smoothness, truth_metrics)
from mjadapt.episode.records import CERT_OK, EpisodeEnd, Event, Observer, StepRecord, Trace
from mjadapt.episode.trace import TraceBuilder

__all__ = ["run_method", "Trace", "StepRecord", "Event", "EpisodeEnd", "Observer", "TraceBuilder",
           "RecordingObserver", "metrics", "truth_metrics", "smoothness", "error_scale",
           "CERT_OK", "TIGHTNESS_SAMPLES", "STEP_STATS", "SATURATION_TOLERANCE",
           "HorizonReach", "StepCertifier", "certify_step"]
