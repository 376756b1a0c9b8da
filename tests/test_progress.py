"""usacq.progress: lines with the elapsed time, steps, bars; the long commands report on
stderr and keep stdout (--json) clean."""

from __future__ import annotations

import io
import json
import re
import time

from usacq.progress import Progress

LINE = re.compile(r"^\[\s*\d+\.\d s\] ")


def test_lines_carry_the_elapsed_time():
    out = io.StringIO()
    p = Progress(out)
    p("first")
    time.sleep(0.12)
    p.say("second")
    lines = out.getvalue().splitlines()
    assert [LINE.sub("", x) for x in lines] == ["first", "second"]
    assert all(LINE.match(x) for x in lines)
    t0, t1 = (float(x[1:].split(" s]")[0]) for x in lines)
    assert t1 - t0 >= 0.1


def test_a_step_says_when_it_ends_and_how_it_failed():
    out = io.StringIO()
    p = Progress(out, bars=False)
    with p.step("compound"):
        pass
    try:
        with p.step("register"):
            raise ValueError("only 3 points")
    except ValueError:
        pass
    text = out.getvalue()
    assert re.search(r"compound: done in \d+\.\d s", text)
    assert re.search(r"register: failed after \d+\.\d s \(ValueError: only 3 points\)", text)


def test_bars_report_to_the_hook_and_disabled_progress_is_silent():
    seen = []

    class Recorder(Progress):
        def on_bar(self, desc, done, total):
            seen.append((desc, done, total))

    out = io.StringIO()
    p = Recorder(out, bars=False)
    with p.bar(3, "render") as bar:
        for _ in range(3):
            bar.update()
    assert seen == [("render", 1, 3), ("render", 2, 3), ("render", 3, 3)]
    quiet = io.StringIO()
    q = Progress(quiet, enabled=False)
    q("nothing")
    with q.step("x"), q.bar(2, "y") as b:
        b.update(2)
    assert quiet.getvalue() == ""


def test_a_drawn_bar_goes_to_the_stream():
    out = io.StringIO()
    with Progress(out).bar(4, "compound") as bar:
        bar.update(4)
    assert "compound" in out.getvalue()


def test_align_json_shows_progress_on_stderr_only(capsys):
    from usacq.cli import main

    assert main(["align", "--sim", "phantom_0", "--protocol", "fast", "--json"]) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out)  # stdout is the JSON alone
    assert result["verdict"] in ("ok", "repeat", "fail")
    lines = captured.err.splitlines()
    assert lines and LINE.match(lines[0]) and "loading" in lines[0]
    assert any("free-air load calibration" in x for x in lines)
    assert any("rotation about x_tcp" in x for x in lines)
    # the tilt reached is reported beside the requested one
    assert abs(result["tilt_reached"]) < 5.0


def test_align_offline_reports_its_steps(capsys):
    from usacq.cli import main

    assert main(["align-offline", "datasets/samples/fig5_phantom5_linear.h5", "--json"]) == 0
    captured = capsys.readouterr()
    json.loads(captured.out)
    err = captured.err
    assert "reading datasets/samples/fig5_phantom5_linear.h5" in err
    assert "load calibration" in err and "estimated: verdict" in err
    assert main(["align-offline", "datasets/samples/fig5_phantom5_linear.h5", "--quiet"]) == 0
    captured = capsys.readouterr()
    assert captured.err == "" and "verdict" in captured.out
