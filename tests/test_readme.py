"""The README's examples: every command parses with the real command line, the examples
whose inputs ship with the repository run and print what the README shows."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _blocks(kind: str) -> list[str]:
    return re.findall(rf"```{kind}\n(.*?)```", README, flags=re.S)


def _console() -> list[tuple[list[str], list[str]]]:
    """(command words, shown output lines) of every ``$`` line in console blocks."""
    out: list[tuple[list[str], list[str]]] = []
    for block in _blocks("console"):
        for line in block.splitlines():
            if line.startswith("$ "):
                out.append((shlex.split(line[2:], comments=True), []))
            elif out and line.strip():
                out[-1][1].append(line)
    return out


COMMANDS = _console()


def test_the_readme_has_examples():
    assert len(COMMANDS) >= 10 and _blocks("python")


@pytest.mark.parametrize("words", [c for c, _ in COMMANDS], ids=lambda w: " ".join(w[:3]))
def test_every_readme_command_parses(words, monkeypatch):
    # a flag the README shows and the command line rejects fails here
    import argparse

    if words[0] == "usacq":
        from usacq.cli import _build_parser

        parser = _build_parser()
    elif words[0] == "bone-eval":
        from bone_eval.cli import build_parser as bone_parser

        parser = bone_parser()
    else:
        pytest.fail(f"README command {words[0]!r} is not one of ours")

    def fail(message: str) -> None:
        raise AssertionError(f"{' '.join(words)}: {message}")

    monkeypatch.setattr(argparse.ArgumentParser, "error", lambda self, m: fail(m))
    parser.parse_args(words[1:])


def _matches(shown: str, actual: str) -> bool:
    pattern = re.escape(shown.rstrip()).replace(r"\ ", " ")
    pattern = re.sub(r"\d+(?=\\? frames/s)", r"\\d+", pattern)  # speed depends on the machine
    # so do durations ("in 14 s", "  2.7 s" in a column)
    pattern = re.sub(r" +\d+(?:\\\.\d+)?(?= s\b)", r" +\\d+(?:\\.\\d+)?", pattern)
    return re.fullmatch(pattern, actual.rstrip()) is not None


def _shipped(word: str) -> bool:
    """A path that ships with the repository (not a generated, ignored data folder)."""
    return (ROOT / word).exists() and not word.startswith(("data/", "build/"))


@pytest.mark.parametrize(
    "words, shown",
    [(c, o) for c, o in COMMANDS if o and all(_shipped(w) for w in c if "/" in w)],
    ids=lambda v: " ".join(v[:3]) if isinstance(v, list) and v and isinstance(v[0], str) else "",
)
def test_readme_outputs_are_what_the_commands_print(words, shown, tmp_path):
    exe = Path(sys.executable).with_name(words[0])
    # in a fresh folder that sees the shipped inputs (what a command writes stays there)
    (tmp_path / "datasets").symlink_to(ROOT / "datasets")
    run = subprocess.run(
        [str(exe), *words[1:]], cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, run.stderr
    actual = run.stdout.splitlines()
    for i, line in enumerate(shown):
        if line.strip() == "...":
            break
        assert i < len(actual) and _matches(line, actual[i]), (
            f"README shows {line!r}, the command prints {actual[i] if i < len(actual) else None!r}"
        )


def test_readme_python_offline_example_runs(capsys, monkeypatch):
    block = next(b for b in _blocks("python") if "read_alignment_log" in b)
    monkeypatch.chdir(ROOT)
    exec(compile(block, "README.md", "exec"), {})
    printed = capsys.readouterr().out.splitlines()
    # every print line shows what it prints in its comment ("..." stands for any text)
    shown = [line.split("#", 1)[1].strip() for line in block.splitlines() if "print(" in line]
    assert len(printed) == len(shown)
    for out, comment in zip(printed, shown, strict=True):
        pattern = ".*".join(re.escape(part.strip()) for part in comment.split("..."))
        assert re.fullmatch(pattern, out.strip()), (out, comment)


@pytest.mark.slow
def test_readme_python_sweep_example_prints_what_it_says(tmp_path, capsys, monkeypatch):
    block = next(b for b in _blocks("python") if "Session.simulated" in b)
    comment = re.search(r"print\(result\.path, result\.frames\)\s*#\s*(\S+) (\d+)", block)
    assert comment, "the sweep example shows what it prints"
    monkeypatch.chdir(tmp_path)
    exec(compile(block, "README.md", "exec"), {})
    path, frames = capsys.readouterr().out.split()[-2:]
    assert (path, frames) == (comment.group(1).rstrip(","), comment.group(2))
