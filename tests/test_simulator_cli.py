"""The `simulator` command: an open-loop speed trial and its input errors."""
from __future__ import annotations

import re

import pytest

from simulator.cli import main


def test_speed_trial_reports_a_steady_forward_speed(capsys):
    assert main(["trial", "--n", "20,20,0,0", "--duration", "60"]) == 0
    out = capsys.readouterr().out
    u_mps = float(re.search(r"surge u = ([+-][0-9.]+) m/s", out).group(1))
    # 1.34 N per propeller against Table 1's surge damping settles near 0.65 m/s.
    assert 0.6 < u_mps < 0.7
    assert "sway v = +0.0000" in out


@pytest.mark.parametrize("argv, message", [
    (["trial", "--n", "20,20"], "--n needs 4 shaft speeds"),
    (["trial", "--n", "1,2,3,4", "--set", "plant.thrust_scale=-1"], "plant.thrust_scale"),
    (["trial", "--n", "1,2,3,4", "--duration", "-5"], "--duration must be a positive"),
])
def test_bad_input_is_a_clear_error(capsys, argv, message):
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_non_numeric_speeds_are_rejected_by_the_parser(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["trial", "--n", "a,b,c,d"])
    assert exc.value.code == 2
    assert "comma-separated shaft speeds" in capsys.readouterr().err
