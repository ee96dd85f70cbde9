"""The ``--ray`` flags of the command line: the one-line hint without the extra, and the
refused combinations (no cluster needed)."""
from __future__ import annotations

import sys

import pytest

from gsplatloc.cli import main


@pytest.mark.parametrize("command", [
    ["localize", "MAP", "SCENE", "--out", "POSES.txt", "--ray", "local"],
    ["evaluate", "MAP", "SCENE", "--ray", "auto", "--workers", "2"],
    ["serve", "MAP", "--ray", "--replicas", "2"],
])
def test_without_ray_the_flag_names_the_extra(command, tmp_path, monkeypatch, capsys):
    from gsplatloc.synthetic import make_scene

    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed: find_spec gives None
    scene = make_scene(tmp_path / "scene", seed=1, width=64, height=48, num_mapping=4, num_query=1)
    args = [str(scene) if a == "SCENE" else str(tmp_path / a) if a in ("MAP", "POSES.txt") else a for a in command]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err == "error: --ray needs the ray extra: pip install 'gsplatloc[ray]'"


@pytest.mark.parametrize("flags, message", [
    (["--ray", "--replicas", "2", "--autoscale", "1:3"], "not allowed with argument"),
    (["--ray", "--autoscale", "3:1"], "MIN:MAX"),
    (["--ray", "--autoscale", "4"], "MIN:MAX"),
])
def test_serve_refuses_bad_scaling(flags, message, capsys):
    with pytest.raises(SystemExit) as e:
        main(["serve", "MAP", *flags])
    assert e.value.code == 2 and message in capsys.readouterr().err
