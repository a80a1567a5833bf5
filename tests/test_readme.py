"""The README's quick start runs as written, and its first lines are the two set-up commands."""

import re
from pathlib import Path

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()


def test_quick_start_runs(capsys):
    import numpy as np

    import reference

    block = re.search(r"```python\n(.*?)```", README, re.S).group(1)
    exec(compile(block, "README quick start", "exec"), {})
    out = capsys.readouterr().out
    printed = np.array(re.search(r"\[([^\]]*)\]", out).group(1).split(), dtype=float)
    # the paper's arm (L = 1.5 m, EI = 20 N m^2, rho A = 0.8 kg/m) is hinged-free: the boundary-value problem's
    # frequencies, 34.26, 111.03, 231.66 rad/s; the README's 4-element mesh is within its h^4 error (measured
    # 6e-4, 5e-3, 1.7e-2: the higher the mode, the fewer elements per wavelength)
    assert np.all(np.abs(printed / reference.frequencies_bvp(1.5, 20.0, 0.8, n=3) - 1) < [1e-3, 1e-2, 3e-2])
    # and the README's comment quotes what the code prints
    quoted = re.search(r"# \[([\d. ]+)\] rad/s", block).group(1).split()
    assert [f"{x:.2f}" for x in printed] == quoted
    assert "True" in out


def test_first_commands_install_run_demo_and_tests():
    commands = [line.strip() for line in README.splitlines()[:12] if line.startswith("    python3 -m venv")]
    assert len(commands) == 2
    assert commands[0].endswith("flexctrl demo") and "pytest" in commands[1]
