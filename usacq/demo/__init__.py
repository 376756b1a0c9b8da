"""The main job, end to end on the simulated forearm (``usacq demo``).

Calibrate the probe load, align the probe with the surface normal (normal_align), sweep
and record, compound the sweep into a volume, evaluate bone visibility (lambda_c, the
classical detector: no torch needed) and register the bone, then write an HTML report;
see :mod:`usacq.demo.steps` (the steps, shared with the GUI) and :mod:`usacq.demo.report`.
"""

from usacq.demo.steps import STEPS, DemoOptions, DemoRun, StepResult, new_run_dir, run_demo

__all__ = ["STEPS", "DemoOptions", "DemoRun", "StepResult", "new_run_dir", "run_demo"]
