"""The scripts of examples/ run, shortened, and print what their docstrings promise.

Each example is one idea, a docstring header and a typed ``main(argv)``; here each runs as a
newcomer runs it (``python examples/NAME.py ARGS``, from the repository root) with arguments
for a run of seconds, and its output is checked for the numbers it exists to show. A new
example without a row in :data:`RUNS` fails :func:`test_every_example_is_run_here`.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys

import pytest

from conftest import REPO_ROOT

EXAMPLES = REPO_ROOT / "examples"

RUNS: dict[str, tuple[list[str], list[str]]] = {
    # example: (its arguments for a short run, regular expressions its output must match)
    "model_dynamics": (["--plant", "king-louie", "--payload-lb", "3"],
                       [r"M\(q\), kg m\^2", r"C\(q, qd\)", r"G\(q\), N m: \[", r"payload 1\.361 kg"]),
    "ct_mpc_baxter": (["--duration", "1.5"],
                      [r"CT-MPC link 1 \(right_s0\): RMS \d", r"CT-MPC link 3 \(right_e0\)", r"final q: "]),
    "grub_inertia": (["--estimator", "rls-mpc", "--duration", "4"],
                     [r"true 0\.0890", r"final estimate 0\.08[5-9]\d kg m\^2"]),
    "tune_one_weight": (["--alphas", "3", "30", "--duration", "2"],
                        [r"alpha = +3: mean RMS error \d", r"alpha = +30: mean RMS error \d", r"best alpha (3|30) "]),
    "read_recording_metrics": ([], [r"king-louie / ct-mpc, [23]\.\d\d s", r"goal: steps; RMS tracking error per joint",
                                 r"link 2: rms_error_deg \d", r"link 4: rms_error_deg \d.*rise_time_95_s \d"]),
    "drive_the_emulator": (["--duration", "1.5"],
                           [r"connected to the emulator on port \d+: \('grub_joint',\)", r"write ok: True"]),
}


def test_every_example_is_run_here_and_has_a_docstring_and_a_typed_main() -> None:
    found = sorted(p.stem for p in EXAMPLES.glob("*.py"))
    assert found == sorted(RUNS)
    for name in found:
        tree = ast.parse((EXAMPLES / f"{name}.py").read_text())
        assert ast.get_docstring(tree), f"{name}.py has no docstring header"
        (main,) = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "main"]
        assert main.returns is not None and all(a.annotation is not None for a in main.args.args), name
        assert ast.get_docstring(main), f"{name}.main has no docstring"


@pytest.mark.parametrize("name", sorted(RUNS))
def test_the_example_runs(name: str) -> None:
    args, expected = RUNS[name]
    ran = subprocess.run([sys.executable, str(EXAMPLES / f"{name}.py"), *args], cwd=REPO_ROOT,
                         capture_output=True, text=True, timeout=300)
    assert ran.returncode == 0, ran.stdout[-3000:] + ran.stderr[-3000:]
    for pattern in expected:
        assert re.search(pattern, ran.stdout), f"{name}: {pattern!r} not in its output:\n{ran.stdout}"
