"""The page's CPU-bound work runs in a spawned process: its errors come back as one line,
its progress as it comes (the success path: tests/gui/test_gui_browser.py compounds and
evaluates a recorded sweep through it)."""

from __future__ import annotations

import pytest

from usacq.gui.worker import run_in_process
from usacq.progress import Progress


class _Seen(Progress):
    def __init__(self) -> None:
        super().__init__(enabled=True, bars=False)
        self.lines: list[str] = []

    def write_line(self, line: str) -> None:
        self.lines.append(line)


def test_a_failure_in_the_worker_is_one_line_naming_the_file(tmp_path):
    missing = tmp_path / "nope.igs.mha"
    with pytest.raises(RuntimeError) as info:
        run_in_process("compound", (str(missing), str(tmp_path / "v.nrrd")), _Seen())
    text = str(info.value)
    assert text.startswith("compound: ") and "nope.igs.mha" in text and "\n" not in text
    assert not (tmp_path / "v.nrrd").exists()


def test_the_volume_is_compounded_over_there_with_its_progress_here(tmp_path):
    from tests.compound import phantoms as ph
    from usacq.io.sequence import write_sequence

    seq = ph.sweep(ph.sphere(ph.sweep_centre(), 1e-3), n=12)
    path = write_sequence(tmp_path / "s.igs.mha", seq.frames, seq.header)
    seen = _Seen()
    bars: list[tuple[str, int, int]] = []
    seen.on_bar = lambda desc, done, total: bars.append((desc, done, total))  # type: ignore[method-assign]
    slices = run_in_process("compound", (str(path), str(tmp_path / "v.nrrd")), seen)
    assert set(slices) == {"i", "j", "k"} and all(v[:4] == b"\x89PNG" for v in slices.values())
    assert (tmp_path / "v.nrrd").exists()
    assert bars[-1] == ("compound", 12, 12)  # the bar, frame by frame, from the worker
    assert any("12/12 frames compounded" in line for line in seen.lines), seen.lines


def test_unknown_work_is_refused():
    with pytest.raises(ValueError, match="unknown task 'reconstruct'"):
        run_in_process("reconstruct", (), _Seen())


def test_evaluation_renders_the_missing_bone_and_scores_it_in_one_process(tmp_path):
    # a simulated sweep recorded over the network has no .gt.npz: the worker renders the
    # scene's bone at the recorded poses, then lambda_c, without a second process
    import numpy as np

    from usacq.acquisition import Session, SweepConfig
    from usacq.io.ground_truth import ground_truth_path, read_ground_truth

    with Session.simulated("forearm", plugins=None, output_dir=str(tmp_path)) as s:
        s.plugins.enabled = []  # no alignment: the frames are what matters here
        result = s.sweep(SweepConfig(length=0.003, speed=0.003, force=5.0), align=False)
    gt = ground_truth_path(result.path)
    recorded = read_ground_truth(gt)  # what the in-process simulator wrote beside it
    gt.unlink()
    seen = _Seen()
    truth = ("forearm", "linear", 0)
    res = run_in_process("evaluate", (str(result.path), str(tmp_path / "ev"), 0.0, truth), seen)
    rendered = read_ground_truth(gt)
    # the same scene, frame by frame: rendered at the recorded (measured) pose where the
    # simulator drew it at the true one, so within the pose's noise (a fraction of a row)
    assert np.mean(rendered.bone_mask != recorded.bone_mask) < 0.01
    both = np.isfinite(rendered.bone_rows) & np.isfinite(recorded.bone_rows)
    assert both.sum() > 0.9 * np.isfinite(recorded.bone_rows).sum()
    assert np.max(np.abs(rendered.bone_rows - recorded.bone_rows)[both]) < 1.0
    assert len(res["lambda_c"]) == result.frames and res["with_bone"] > 0
    assert (tmp_path / "ev" / "tilt_study.md").exists()
    said = " ".join(seen.lines)
    assert said.index("rendering the bone annotation") < said.index("lambda_c of every frame")
