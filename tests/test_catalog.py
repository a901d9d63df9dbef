"""The one catalog of controllers (controllers.catalog), the one list of plants (plant.names) and the import
direction of the layers."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

import plant
from conftest import REPO_ROOT, SimRuntime
from console.app import create_app
from console.control import control_modes
from controllers.catalog import CONTROLLERS, LIVE_MODES, entry, modes_for
from controllers.registry import make_controller


@pytest.mark.parametrize("c", CONTROLLERS, ids=lambda c: c.name)
def test_every_catalog_entry_builds_and_steps_on_each_plant_it_names(c) -> None:
    """An entry without its builder (or a builder that fails on a plant it claims) is caught here."""
    for name in c.plants or plant.PLANT_NAMES:
        model = plant.load_model(name)
        ctl = make_controller(c.name, model, 0.01, 5)
        ctl.reset(model.rest_input())
        out = ctl.step(model.rest_state(), model.rest_state()[model.n_joints:2 * model.n_joints])
        assert out.u.shape == (model.n_inputs,) and (out.u >= model.u_min - 1e-9).all()


def test_the_console_the_cli_and_the_api_offer_the_catalog_s_modes() -> None:
    from console.cli import build_parser

    for name in plant.PLANT_NAMES:
        assert control_modes(name) == modes_for(name)
    assert modes_for(None) == LIVE_MODES and "nl-ctl" not in LIVE_MODES  # experiments only
    serve = next(a for a in build_parser()._subparsers._group_actions[0].choices["serve"]._actions
                 if a.dest == "controller")
    assert tuple(serve.choices) == LIVE_MODES
    with SimRuntime("grub", warm_up=False) as rt:
        schema = TestClient(create_app(rt, None)).get("/openapi.json").json()["components"]["schemas"]
    assert schema["ControllerRequest"]["properties"]["name"]["enum"] == list(LIVE_MODES)
    assert schema["PlantRequest"]["properties"]["name"]["enum"] == list(plant.PLANT_NAMES)


def test_an_unknown_name_is_refused_with_the_known_ones() -> None:
    with pytest.raises(ValueError, match="known controllers: ct-mpc, fs-mpc"):
        entry("pid")
    assert entry("mrac-direct").family == "adaptive"


def test_the_catalogs_and_the_cli_need_no_numpy() -> None:
    """``softarm --help`` lists the choices without loading the numerical stack."""
    code = "import sys, plant, plant.names, controllers.catalog, console.cli; print('numpy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr


def test_parsing_a_goal_script_loads_no_plant_model() -> None:
    """A goal script's ``payload=3lb`` needs the pound, not Pinocchio and the plant catalog."""
    code = ("import sys; from controllers.goals import parse_goal_script; "
            "print(sorted({'pinocchio', 'plant.catalog'} & set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "[]", (out.stdout, out.stderr)


_LOWER = {"plant": ("controllers", "console", "web"), "controllers": ("console", "web")}


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package", sorted(_LOWER))
def test_the_layers_import_one_way(package: str) -> None:
    """plant knows nothing of controllers or the console; controllers nothing of the console."""
    wrong = {str(p.relative_to(REPO_ROOT)): sorted(_imports(p) & set(_LOWER[package]))
             for p in (REPO_ROOT / package).rglob("*.py")}
    assert not {k: v for k, v in wrong.items() if v}


def test_the_lqr_baseline_is_ct_mpc_where_no_bound_binds_and_clips_where_one_does() -> None:
    """The mode added through the catalog: one entry, controllers/lqr.py, one builder line."""
    from console.loop.core import control_ticks
    from controllers.mpc import LinearizedMPC
    from plant.simulator import SimulatedPlant

    model = plant.load_model("king-louie")
    sim = SimulatedPlant.create("king-louie")
    lqr, mpc = make_controller("lqr", model, 1 / 300, 35), LinearizedMPC(model, "ct", 1 / 300, 35)
    mpc.reset(sim.u)
    free = binding = 0
    goal = np.deg2rad([0.0, 60.0, 60.0, 60.0])  # far enough that the chambers saturate
    for tick in control_ticks(sim, lqr, lambda t: goal, 600, 300.0):
        ref = mpc.step(tick.measurement.x, goal)  # CT-MPC from the same state and held input
        mpc.u_applied = tick.output.u.copy()
        u = tick.output.u
        assert (u >= model.u_min).all() and (u <= model.u_max).all()
        if ref.plan.unconstrained.all():
            free += 1
            assert np.allclose(u, ref.u, atol=1e-9)
        elif not np.allclose(u, ref.u, atol=1e-6):
            binding += 1
    assert free > 50 and binding > 10, (free, binding)  # both kinds of tick were seen
    q_end = np.rad2deg(tick.measurement.q_rad[1:])
    assert np.all(q_end > 20.0), q_end  # it drives every link towards the goal (2 s of a 60 deg step)
