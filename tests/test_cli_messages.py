"""Every message of the command line and the result store is true: a file it names exists, a state
it gives is the one the run is in, an entry it cannot read is named with why, and what it leaves
out is said. Real store folders and real commands (in-process through
:func:`safectrl.cli.main.main`, or a subprocess where the operating system must refuse a write)."""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest

cli = importlib.import_module("safectrl.cli.main")  # the module (safectrl.cli.main is also the function's name)


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """``safectrl ARGV`` in-process: (exit code, stdout, stderr), a usage error's SystemExit included."""
    try:
        code = cli.main(argv)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    out, err = capsys.readouterr()
    return code, out, err


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, f"one line on stderr, got:\n{err}"
    return lines[0]


# ---------------------------------------------------------------------------------------------
# A directory where a file is expected


@pytest.mark.parametrize("where", ["tasks", "compare", "compare --tasks", "train --task"])
def test_a_directory_given_as_a_task_or_experiment_file_is_called_a_directory(
        where: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "my_task.toml"
    folder.mkdir()
    out = tmp_path / "runs"
    argv = {"tasks": ["tasks", str(folder)],
            "compare": ["compare", str(folder), "--out", str(out)],
            "compare --tasks": ["compare", "--tasks", str(folder), "--out", str(out)],
            "train --task": ["train", "--task", str(folder), "--method", "mpc", "--out", str(out)]}[where]
    code, _, err = run(argv, capsys)
    line = one_line(err)
    assert code == 2 and str(folder) in line, line
    assert "is a directory" in line and "does not exist" not in line, line
    assert ".toml file" in line, "it says what is expected instead"
    assert not out.exists(), "refused before any work"
