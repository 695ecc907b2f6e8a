from __future__ import annotations

import subprocess
import sys

import pytest

from sgloc_colmap.cli import main

from .conftest import shared_dataset


@pytest.mark.parametrize(
    "argv",
    [[], ["convert"], ["convert", "7scenes"], ["convert", "12scenes"], ["convert", "colmap"],
     ["convert", "triangulate"], ["convert", "synthetic"], ["map"], ["submaps"], ["pairs"], ["localize"], ["evaluate"],
     ["demo"]],
)
def test_every_command_has_help(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv + ["--help"])
    assert e.value.code == 0
    assert "usage: sgloc" in capsys.readouterr().out


def test_bad_input_is_one_line(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "sgloc_colmap.cli", "evaluate", "--gt", str(tmp_path), "--results", str(tmp_path / "r.txt")],
        capture_output=True, text=True,
    )
    assert result.returncode == 2
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "not a COLMAP model" in lines[0] and str(tmp_path) in lines[0]
    assert "Traceback" not in result.stderr


def test_convert_colmap_reports_problems(caplog):
    herzjesu = shared_dataset("herzjesu_p8")
    assert main(["convert", "colmap", str(herzjesu / "gt"), str(herzjesu / "images")]) == 2
    assert "no 3D points" in caplog.text


def test_ctrl_c_is_one_line_with_the_resume_hint(monkeypatch, caplog):
    import sgloc_colmap.localize_sfm as localize_sfm

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(localize_sfm, "run_from_args", interrupted)
    assert main(["localize", "--map", "m", "--queries", "q", "--images", "i", "--results", "r"]) == 130
    errors = [r for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 1 and "interrupted" in errors[0].message and "--resume" in errors[0].message
