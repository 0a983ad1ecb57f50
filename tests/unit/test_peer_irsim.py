"""bench/peer_irsim.py: one room for both simulators; it skips cleanly where irsim is missing."""

from __future__ import annotations

import importlib.util
import json

import pytest

from bench import peer_irsim


def test_the_room_is_the_same_for_both():
    w = peer_irsim.our_world()
    # 4 perimeter walls + the 7 obstacles, in ours and in IR-SIM's YAML alike
    assert len(w.statics) == 4 + 7
    yaml = peer_irsim.irsim_yaml()
    assert yaml.count("- shape:") == 4 + 7
    assert "number: 360" in yaml and "range_max: 10.0" in yaml
    a, b = peer_irsim.commands(50, 3), peer_irsim.commands(50, 3)
    assert (a == b).all() and (a[:, 0] >= 0).all() and (a[:, 0] <= peer_irsim.V_MAX).all()


@pytest.mark.skipif(importlib.util.find_spec("irsim") is not None, reason="irsim is installed here")
def test_skips_without_irsim(capsys):
    peer_irsim.main(["--steps", "5", "--runs", "1"])  # returns: exit status 0
    res = json.loads(capsys.readouterr().out)
    assert res["skipped"] is True and "irsim" in res["reason"] and res["target_ratio"] == 3.0


@pytest.mark.parametrize("args", [["--steps", "0"], ["--irsim-python", "/nonexistent/python"]])
def test_bad_arguments_exit_2(args, capsys):
    with pytest.raises(SystemExit) as e:
        peer_irsim.main(args)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:")
