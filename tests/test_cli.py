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
     ["demo"], ["config"], ["track"], ["view"]],
)
def test_every_command_has_help(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv + ["--help"])
    assert e.value.code == 0
    assert "usage: sgloc" in capsys.readouterr().out


def test_a_command_imports_its_own_module_alone():
    code = ("import sys; from sgloc_colmap.cli import build_parser; "
            "args = build_parser(sys.argv[1:]).parse_args(sys.argv[1:]); "
            "print(args.run.__module__, sorted(m for m in ('sgloc_colmap.build_map', 'sgloc_colmap.viewer', "
            "'sgloc_colmap.localize_sfm', 'data_tools.seven_scenes', 'torch') if m in sys.modules))")
    run = lambda *argv: subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True,  # noqa: E731
                                       check=True).stdout.split()
    assert run("evaluate", "--gt", "g", "--results", "r") == ["sgloc_colmap.evaluate", "[]"]
    assert run("convert", "7scenes", "scene", "out")[0] == "data_tools.seven_scenes"
    with pytest.raises(SystemExit):  # a wrong command still gets argparse's message and the list of commands
        main(["mpa"])


def test_bad_input_is_one_line(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "sgloc_colmap.cli", "evaluate", "--gt", str(tmp_path),
         "--results", str(tmp_path / "r.txt")],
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


def test_set_assignments_nest_and_parse_values():
    from sgloc_colmap.conf import parse_assignments

    assert parse_assignments(["topk=3", "icomma.steps=[60,30]", "features=sift", "max_side=None", "filter=false",
                              "min_psnr=9.5"]) == {"topk": 3, "icomma": {"steps": [60, 30]}, "features": "sift",
                                                   "max_side": None, "filter": False, "min_psnr": 9.5}
    from sgloc_colmap.errors import InputError

    with pytest.raises(InputError, match="field=value"):
        parse_assignments(["topk"])


def test_localize_takes_conf_and_set(monkeypatch, tmp_path):
    import sgloc_colmap.localize_sfm as localize_sfm
    from sgloc_colmap.localization import make_conf

    seen = {}
    monkeypatch.setattr(localize_sfm, "main", lambda *a, **k: seen.update(k))
    conf_file = tmp_path / "conf.json"
    conf_file.write_text('{"preset": "pnp+photos", "min_psnr": 8.0}')
    argv = ["localize", "--map", "m", "--queries", "q", "--images", "i", "--results", "r"]
    assert main(argv + ["--set", "topk=3", "--set", "photos=2", "--set", "icomma.steps=[60,30]"]) == 0
    conf = make_conf(seen["conf"])
    assert conf.topk == 3 and conf.photos == 2 and conf.icomma.steps == (60, 30)
    assert main(argv + ["--conf", str(conf_file), "--set", "topk=4"]) == 0
    conf = make_conf(seen["conf"])
    assert conf.photos == 3 and conf.min_psnr == 8.0 and conf.topk == 4


def test_map_takes_set_for_every_stage(monkeypatch):
    import sgloc_colmap.build_map as build_map
    from sgloc_colmap.mapping import make_conf

    seen = {}
    monkeypatch.setattr(build_map, "main", lambda *a, **k: seen.update(args=a, kwargs=k))
    assert main(["map", "--colmap", "c", "--images", "i", "--out", "o", "--preset", "cpu", "--set", "iterations=500",
                 "--set", "submaps.side=2.5", "--set", "retrieval.epochs=7"]) == 0
    conf = make_conf(seen["args"][3])
    assert conf.iterations == 500 and conf.max_side == 384  # the cpu preset's, with the override
    assert seen["kwargs"]["submaps"] == {"side": 2.5} and seen["kwargs"]["retrieval"] == {"epochs": 7}


@pytest.mark.parametrize("argv, closest", [
    (["config", "show", "localize", "--set", "topkk=3"], "'topk'"),
    (["config", "show", "localize", "--set", "icomma.step=[1]"], "'steps'"),
    (["config", "show", "map", "--set", "iteration=3"], "'iterations'"),
    (["config", "show", "map", "--set", "retrieval.epoch=3"], "'epochs'"),
])
def test_a_typo_names_the_closest_field(argv, closest, caplog):
    assert main(argv) == 2
    errors = [r.message for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 1 and f"did you mean {closest}?" in errors[0]


def test_config_show_prints_fields_with_their_docs(capsys):
    assert main(["config", "show", "localize", "--conf", "pnp+photos", "--set", "topk=2"]) == 0
    out = capsys.readouterr().out
    assert "photos = 3" in out and "topk = 2  # coarse candidates" in out and "icomma.steps = " in out
    assert main(["config", "show", "map", "--conf", "cpu"]) == 0
    out = capsys.readouterr().out
    assert "iterations = 1000" in out and "submaps.side" in out and "retrieval.epochs" in out
