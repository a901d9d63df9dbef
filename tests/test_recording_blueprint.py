"""The blueprint written into every recording (console.recording_blueprint): rerun opens a file
laid out in the tabs that apply to it, and every view shows entities the writers really wrote
(the experiments' write_run_recording, the live recorder, the comparison file), with a
series' column names and colours for as many columns as the entity has. And `softarm
recordings compare`: both runs in one file under A/ and B/ from t = 0, the metrics side by
side, in the terminal and as JSON, and a clear refusal of a file that is not a recording."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
import uuid
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pytest
from conftest import REPO_ROOT, rrd_entities
from rerun.chunk import RrdReader

from console.recording import (
    RunArrays,
    compare_recordings,
    format_comparison,
    write_comparison,
    write_run_recording,
)
from console.recording_blueprint import TAB_NAMES
from console.recording_layout import (
    COMPARE_METRICS,
    EVENTS,
    GOAL,
    GOAL_GHOST,
    META_RUN,
    Q_REF,
    TIMELINE,
    TRANSFORMS,
    Q,
)

JOINTS = ("shoulder", "elbow")
INPUTS = ("shoulder/p_des_plus", "elbow/p_des_plus", "shoulder/p_des_minus", "elbow/p_des_minus")
RATE_HZ = 100.0
N = 300  # 3 s


# -- synthetic experiment recordings ------------------------------------------------------


def make_run(t0_s: float = 0.0, error_deg=(2.0, 0.5), adaptive: bool = False, pressures: bool = True,
             estimator: bool = False, joints: tuple[str, ...] = JOINTS, n_inputs: int | None = None) -> RunArrays:
    """A run of ``len(joints)`` joints: the first joint's goal steps by 20 deg at 1 s, the others'
    stay; q trails each goal by ``error_deg`` (so the RMS tracking errors are those numbers)."""
    n = len(joints)
    t = t0_s + np.arange(N) / RATE_HZ
    goal_deg = np.tile(10.0 * np.arange(n), (N, 1))
    goal_deg[t >= t0_s + 1.0, 0] += 20.0
    err = np.resize(np.asarray(error_deg, dtype=float), n)
    q = np.deg2rad(goal_deg - err)
    nu = n_inputs if n_inputs is not None else (2 * n if pressures else n)
    p = np.full((N, n), 40.0) if pressures else np.zeros((N, 0))
    step = 1e-4 + 1e-5 * np.sin(np.arange(N))
    run = RunArrays(
        t_s=t, q_rad=q, qd_rad_s=np.zeros((N, n)), p_plus_kpa=p, p_minus_kpa=p * 0.5,
        u=np.tile(np.linspace(30.0, 60.0, nu), (N, 1)), q_goal_rad=np.deg2rad(goal_deg),
        step_time_s=step, qp_time_s=step / 2, fallbacks=(np.arange(N) == 150).astype(float),
    )
    if adaptive:
        run.q_ref_rad, run.omega_rad_s2 = q + 0.01, np.full((N, n), 0.2)
        run.theta = np.tile([1.0, 2.0, 3.0], (N, 1)) + np.arange(N)[:, None] * 1e-3
    if estimator:
        run.inertia_kg_m2 = np.full(N, 0.09)
    return run


def write_experiment(path: Path, label: str = "CT-MPC", joints: tuple[str, ...] = JOINTS,
                     inputs: tuple[str, ...] = INPUTS, **kw) -> Path:
    adaptive = kw.get("adaptive", False)
    run = make_run(joints=joints, n_inputs=len(inputs), **kw)
    meta = {"experiment": "blueprint-test", "plant": "king-louie", "controller": "ct-mpc", "label": label,
            "seed": 1}
    return write_run_recording(path, run, joints, inputs, meta,
                               adapted_links=joints if adaptive else (), theta_names=("a", "b", "c") if adaptive else ())


# -- reading a file's blueprint back -------------------------------------------------------


@dataclass
class View:
    id: str
    kind: str  # rerun's class identifier: TimeSeries, TextLog, TextDocument, 3D
    name: str
    origin: str
    query: list[str] = field(default_factory=list)
    overrides: dict[str, dict] = field(default_factory=dict)  # entity: {component: value}
    eye: dict = field(default_factory=dict)  # a 3D view's EyeControls3D: {position, look_target, eye_up}


@dataclass
class Blueprint:
    application_id: str
    views: dict[str, View]
    containers: dict[str, dict]
    root: str

    def children(self, ref: str) -> list[str]:
        kind, _, cid = ref.partition("/")
        return list(self.containers[cid]["contents"]) if kind == "container" else []

    def name_of(self, ref: str) -> str:
        kind, _, rid = ref.partition("/")
        return self.views[rid].name if kind == "view" else self.containers[rid].get("name", "")

    def tabs(self) -> list[str]:
        """The names of the tabs (the Tabs container's children), in order."""
        tabs = [c for c in self.containers.values() if c["kind"] == 1]
        assert len(tabs) == 1, tabs
        return [self.name_of(ref) for ref in tabs[0]["contents"]]

    def reachable_views(self) -> list[View]:
        out, todo = [], [f"container/{self.root}"]
        while todo:
            ref = todo.pop()
            if ref.startswith("view/"):
                out.append(self.views[ref.partition("/")[2]])
            todo.extend(self.children(ref))
        return out

    def views_in_tab(self, tab: str) -> list[View]:
        [tabs] = [c for c in self.containers.values() if c["kind"] == 1]
        [ref] = [r for r in tabs["contents"] if self.name_of(r) == tab]
        out, todo = [], [ref]
        while todo:
            r = todo.pop(0)
            if r.startswith("view/"):
                out.append(self.views[r.partition("/")[2]])
            todo.extend(self.children(r))
        return out

    def view(self, name: str) -> View:
        [v] = [v for v in self.views.values() if v.name == name]
        return v


def _last(batch, name: str):
    value = batch.column(name).to_pylist()[-1]
    return value


def _one(value):
    return value[0] if isinstance(value, list) and len(value) == 1 else value


def read_blueprint(path: Path) -> Blueprint:
    """The blueprint store of a .rrd: its views (kind, name, origin, query, overrides per entity),
    containers (kind, name, contents) and root container. Container kinds: 1 tabs, 2 horizontal,
    3 vertical, 4 grid."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reader = RrdReader(str(path))
        [store] = reader.blueprints()
        chunks = list(reader.stream(store=store))
    views: dict[str, View] = {}
    containers: dict[str, dict] = {}
    root = None
    override = re.compile(r"^/view/([^/]+)/ViewContents/overrides(/.+?)/visualizers(/[^/]+)?$")
    for chunk in chunks:
        e, batch = chunk.entity_path, chunk.to_record_batch()
        cols = batch.schema.names
        parts = e.strip("/").split("/")
        if e == "/viewport":
            raw = bytes(_one(_last(batch, "ViewportBlueprint:root_container")))
            root = str(uuid.UUID(bytes=raw))
        elif parts[0] == "container" and len(parts) == 2:
            c = containers.setdefault(parts[1], {"contents": [], "kind": None})
            if "ContainerBlueprint:container_kind" in cols:
                c["kind"] = _one(_last(batch, "ContainerBlueprint:container_kind"))
            if "ContainerBlueprint:contents" in cols:
                c["contents"] = list(_last(batch, "ContainerBlueprint:contents") or [])
            if "ContainerBlueprint:active_tab" in cols:
                c["active"] = _one(_last(batch, "ContainerBlueprint:active_tab"))
            if "ContainerBlueprint:display_name" in cols:
                c["name"] = _one(_last(batch, "ContainerBlueprint:display_name"))
        elif parts[0] == "view":
            v = views.setdefault(parts[1], View(parts[1], "", "", ""))
            if len(parts) == 2:
                v.kind = _one(_last(batch, "ViewBlueprint:class_identifier"))
                v.name = _one(_last(batch, "ViewBlueprint:display_name")) or ""
                v.origin = _one(_last(batch, "ViewBlueprint:space_origin"))
            elif parts[2:] == ["EyeControls3D"]:
                v.eye = {c.split(":")[1]: _one(_last(batch, c)) for c in cols if c.startswith("EyeControls3D:")}
            elif parts[2:] == ["ViewContents"] and "ViewContents:query" in cols:
                v.query = list(_last(batch, "ViewContents:query") or [])
            elif (m := override.match(e)) and any(c.startswith("SeriesLines:") for c in cols):
                v.overrides.setdefault(m.group(2), {}).update(
                    {c: _last(batch, c) for c in cols if c.startswith("SeriesLines:")})
    assert root is not None and root in containers
    return Blueprint(store.application_id, views, containers, root)




def columns_of(batches: list) -> int | None:
    """How many columns (series) the time series of an entity has (None: it is no time series)."""
    for batch in batches:
        if "Scalars:scalars" in batch.schema.names and batch.num_rows:
            return len(batch.column("Scalars:scalars").to_pylist()[0])
    return None


def first_time_ns(batches: list) -> int:
    return min(int(pc.min(pc.cast(b.column(TIMELINE), "int64")).as_py()) for b in batches
               if TIMELINE in b.schema.names and b.num_rows)


def recording_application_id(path: Path) -> str:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        [store] = RrdReader(str(path)).recordings()
    return store.application_id


def check_views_name_what_is_written(path: Path, empty_ok: set[str] = frozenset()) -> Blueprint:
    """Every entity a view of ``path``'s blueprint includes (its ``+`` rules, ``$origin``
    expanded) is in the recording, and every SeriesLines override is of a written time series
    with one name (and colour, width, visibility) per column. ``empty_ok``: origins of views that
    may show nothing in this file (say why where used)."""
    bp = read_blueprint(path)
    entities = rrd_entities(path)
    assert bp.application_id == recording_application_id(path)  # rerun applies it to this recording
    views = bp.reachable_views()
    assert views and {v.id for v in views} == set(bp.views)  # no view left out of the layout
    for v in views:
        rules = [r.replace("$origin", v.origin.rstrip("/") if v.origin != "/" else "") for r in v.query]
        included = [r[2:].strip() if r.startswith("+ ") else r for r in rules if not r.startswith("- ")]
        assert included, (v.name, v.query)
        for rule in included:
            if rule.endswith("/**"):
                base = rule[: -len("/**")] or "/"
                found = any(e == base or e.startswith(base.rstrip("/") + "/") for e in entities)
                if not found and base in empty_ok:
                    continue
            else:
                found = rule in entities
            assert found, f"view {v.name!r} shows {rule!r}, which {path.name} does not have"
        for entity, lines in v.overrides.items():
            assert entity in entities, f"view {v.name!r} overrides {entity!r}, which {path.name} does not have"
            assert any(entity == r or entity.startswith(r.removesuffix("**")) for r in included), (v.name, entity)
            k = columns_of(entities[entity])
            assert k is not None, (v.name, entity)
            for component, value in lines.items():
                assert len(value) == k, (v.name, entity, component, value, k)
    return bp


def visible(view: View, entity: str) -> list[bool]:
    return list(view.overrides[entity]["SeriesLines:visible_series"])


# -- (a) and (b): the blueprint of an experiment's file -------------------------------------


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    """Experiment files: adaptive and plain pneumatic runs, an estimator run, an impedance arm
    (Baxter's kind: no pressures, one command per joint)."""
    root = tmp_path_factory.mktemp("blueprint")
    return {
        "adaptive": write_experiment(root / "adaptive.rrd", "adaptive", adaptive=True),
        "plain": write_experiment(root / "plain.rrd", "CT-MPC", t0_s=5.0, error_deg=(3.0, 1.0)),
        "estimator": write_experiment(root / "estimator.rrd", "estimator", estimator=True),
        "impedance": write_experiment(root / "impedance.rrd", "impedance", inputs=JOINTS, pressures=False),
    }


# Experiment files hold no events (the experiments log none): their events view shows nothing.
NO_EVENTS = {f"/{EVENTS}"}


def test_an_adaptive_run_opens_in_every_tab_that_applies(files) -> None:
    bp = read_blueprint(files["adaptive"])
    assert bp.tabs() == [TAB_NAMES[k] for k in ("tracking", "chambers", "adaptation", "timing", "run")]
    [tabs] = [c for c in bp.containers.values() if c["kind"] == 1]
    assert tabs["active"] == tabs["contents"][0]  # it opens on the tracking tab
    adaptation = bp.views_in_tab(TAB_NAMES["adaptation"])
    assert [v.query for v in adaptation] == [["+ /adaptive/theta"], ["+ /adaptive/omega_rad_s2"]]
    tracking = bp.views_in_tab(TAB_NAMES["tracking"])
    assert [v.name.split(" [")[0] for v in tracking] == ["J1 shoulder", "J2 elbow"]  # one plot per joint
    assert all(v.query == ["+ /plant/q_deg", "+ /goal/q_deg", "+ /adaptive/q_ref_deg"] for v in tracking)
    timing = bp.views_in_tab(TAB_NAMES["timing"])
    assert {q for v in timing for q in v.query} == {"+ /controller/step_time_us", "+ /controller/qp_time_us",
                                                     "+ /controller/fallbacks"}
    run = bp.view(TAB_NAMES["run"])
    assert run.kind == "TextDocument" and run.origin == f"/{META_RUN}"
    assert all(v.kind != "3D" for v in bp.views.values())  # no URDF in an experiment's file: no 3D view


def test_a_run_without_adaptive_series_has_no_adaptation_tab(files) -> None:
    bp = read_blueprint(files["plain"])
    assert bp.tabs() == [TAB_NAMES[k] for k in ("tracking", "chambers", "timing", "run")]
    queries = {q for v in bp.views.values() for q in v.query}
    assert not any("adaptive/" in q or "estimator/" in q for q in queries)
    for v in bp.views_in_tab(TAB_NAMES["tracking"]):
        assert v.query == ["+ /plant/q_deg", "+ /goal/q_deg"] and "q_ref" not in v.name


def test_an_estimator_run_shows_the_estimated_inertia(files) -> None:
    bp = read_blueprint(files["estimator"])
    assert bp.tabs() == [TAB_NAMES[k] for k in ("tracking", "chambers", "adaptation", "timing", "run")]
    assert [v.query for v in bp.views_in_tab(TAB_NAMES["adaptation"])] == [["+ /estimator/inertia_kg_m2"]]


def test_an_arm_without_chambers_gets_its_commands_instead(files) -> None:
    bp = read_blueprint(files["impedance"])
    tabs = bp.tabs()
    assert TAB_NAMES["chambers"] not in tabs
    assert tabs == [TAB_NAMES["tracking"], f"{TAB_NAMES['commands']} (command/u)", TAB_NAMES["timing"],
                    TAB_NAMES["run"]]
    [commands] = [v for v in bp.reachable_views() if v.name.startswith(TAB_NAMES["commands"])]
    assert commands.query == ["+ /command/u"]
    assert not any("p_plus" in q or "p_minus" in q for v in bp.views.values() for q in v.query)


@pytest.mark.parametrize("kind", ["adaptive", "plain", "estimator", "impedance"])
def test_every_view_of_an_experiment_s_file_shows_what_the_file_has(files, kind) -> None:
    bp = check_views_name_what_is_written(files[kind], empty_ok=NO_EVENTS)
    assert len(bp.reachable_views()) >= 7


def test_the_blueprint_check_catches_a_blueprint_the_file_does_not_match(tmp_path) -> None:
    """The check above can fail: a view of a series the file lacks (q_ref), and overrides for
    more columns than the series has (three joints named, two written)."""
    import rerun as rr

    from console.recording_blueprint import recording_blueprint
    from console.recording_layout import RecordingContents

    def write(path: Path, contents: RecordingContents) -> Path:
        rec = rr.RecordingStream(application_id="softarm", recording_id=path.stem)
        rec.save(str(path))
        rec.log(META_RUN, rr.TextDocument("{}"), static=True)
        for series in (Q, GOAL):
            rec.send_columns(series.entity, indexes=[rr.TimeColumn(TIMELINE, duration=np.arange(3) * 0.1)],
                             columns=rr.Scalars.columns(scalars=np.zeros((3, 2))))
        rec.send_blueprint(recording_blueprint(contents), make_active=True, make_default=True)
        rec.flush()
        rec.disconnect()
        return path

    fine = RecordingContents(joint_names=JOINTS, input_names=INPUTS, series=frozenset({Q.entity, GOAL.entity}))
    check_views_name_what_is_written(write(tmp_path / "fine.rrd", fine), empty_ok=NO_EVENTS)
    with_q_ref = RecordingContents(joint_names=JOINTS, input_names=INPUTS, adapted_links=JOINTS,
                                   series=frozenset({Q.entity, GOAL.entity, Q_REF.entity}))
    with pytest.raises(AssertionError, match="adaptive/q_ref_deg"):
        check_views_name_what_is_written(write(tmp_path / "q_ref.rrd", with_q_ref), empty_ok=NO_EVENTS)
    three = RecordingContents(joint_names=(*JOINTS, "wrist"), input_names=INPUTS,
                              series=frozenset({Q.entity, GOAL.entity}))
    with pytest.raises(AssertionError, match="SeriesLines"):
        check_views_name_what_is_written(write(tmp_path / "three.rrd", three), empty_ok=NO_EVENTS)


def test_each_joint_s_plots_show_that_joint_only(files) -> None:
    bp = read_blueprint(files["adaptive"])
    tracking = bp.views_in_tab(TAB_NAMES["tracking"])
    for j, v in enumerate(tracking):
        want = [k == j for k in range(len(JOINTS))]
        for entity in (f"/{Q.entity}", f"/{GOAL.entity}", f"/{Q_REF.entity}"):
            assert visible(v, entity) == want, (v.name, entity)
        names = v.overrides[f"/{Q.entity}"]["SeriesLines:names"]
        assert names[j] == f"q {JOINTS[j]}"
    chambers = bp.views_in_tab(TAB_NAMES["chambers"])
    assert [v.name.split(" [")[0] for v in chambers] == ["J1 shoulder", "J2 elbow"]
    for j, v in enumerate(chambers):
        assert visible(v, "/plant/p_plus_kpa") == [k == j for k in range(len(JOINTS))]
        # the command holds every input: this joint's two chambers only
        assert visible(v, "/command/u") == [name.split("/")[0] == JOINTS[j] for name in INPUTS], v.name


# -- (b) the live recorder's files -----------------------------------------------------------


@pytest.fixture(scope="module")
def live_file(tmp_path_factory) -> Path:
    """A live recording of King Louie (adaptive on two joints, with its URDF and events),
    written by the recorder without its thread (close() writes what is left)."""
    from console.recorder import RunRecorder, RunSpec
    from plant.catalog import load_model

    model = load_model("king-louie")
    root = tmp_path_factory.mktemp("live")
    rec = RunRecorder(root, log_urdf=True)
    spec = RunSpec(plant="king-louie", controller="ct-mpc", joint_names=tuple(model.joint_names),
                   input_names=tuple(model.input_names), pressures=True, adapted_links=("kl_elbow", "kl_wrist"),
                   theta_names=("a", "b"), urdf_path=model.urdf_path, control_rate_hz=300.0,
                   started_wall_s=time.time())
    rec.start_run(spec)
    n = len(model.joint_names)
    for k in range(450):  # 1.5 s at 300 Hz, from t = 10 s
        t = 10.0 + k / 300.0
        goal = np.full(n, 0.3 if t >= 10.5 else 0.0)
        ok = rec.append(t, goal - 0.02, np.zeros(n), np.full(n, 40.0), np.full(n, 20.0), goal,
                        np.full(2 * n, 35.0), 150.0, 200.0 if k != 100 else 5000.0, 0.0,
                        np.array([0.1, 0.2]), np.array([0.0, 0.1]), np.array([1.0, 2.0]))
        assert ok
        if k == 150:
            rec.event("goal", "steps: 0.3 rad")
        if k == 300:
            rec.event("gains", "q: 2.0")
    rec.close()
    [path] = sorted(root.glob("*.rrd"))
    return path


def test_a_live_recording_s_blueprint_shows_what_the_recorder_wrote(live_file) -> None:
    bp = check_views_name_what_is_written(live_file)  # live runs have events: no view may be empty
    assert bp.tabs() == [TAB_NAMES[k] for k in ("tracking", "chambers", "adaptation", "timing", "run")]
    [arm] = [v for v in bp.reachable_views() if v.kind == "3D"]
    assert "ghost" in arm.name
    assert {"+ /king_louie_arm/**", f"+ /{TRANSFORMS}/**", f"+ /{GOAL_GHOST}/**"} <= set(arm.query)
    from console.recording_scene import robot_scene
    from plant.catalog import load_model

    model = load_model("king-louie")
    eye = robot_scene(model.urdf_path, model.joint_names).eye  # it opens looking at the arm
    np.testing.assert_allclose(arm.eye["position"], eye[0], atol=1e-6)
    np.testing.assert_allclose(arm.eye["look_target"], eye[1], atol=1e-6)
    entities = rrd_entities(live_file)
    assert any(e.startswith(f"/{TRANSFORMS}/") for e in entities)
    assert any(e.startswith(f"/{GOAL_GHOST}/{TRANSFORMS}/") for e in entities)  # the ghost moves to q_goal
    [events] = [v for v in bp.reachable_views() if v.kind == "TextLog"]
    assert events.origin == f"/{EVENTS}" and f"/{EVENTS}/goal" in entities and f"/{EVENTS}/gains" in entities
    timing = {q for v in bp.views_in_tab(TAB_NAMES["timing"]) for q in v.query}
    assert timing == {"+ /controller/step_time_us", "+ /controller/tick_latency_us", "+ /controller/deadline_misses"}
    [latency] = [v for v in bp.views_in_tab(TAB_NAMES["timing"]) if "latency" in v.name]
    assert "3333 us" in latency.name  # the deadline: one control period at 300 Hz
    tracking = bp.views_in_tab(TAB_NAMES["tracking"])
    assert [v.name.split(" [")[0] for v in tracking] == [
        "J1 kl_shoulder_abduction", "J2 kl_shoulder_flexion", "J3 kl_elbow", "J4 kl_wrist", "payload"]
    # q_ref is in the plots of the adapted joints only, as the column of that joint
    for v in tracking[:4]:
        joint = v.name.split(" ")[1]
        if joint in ("kl_elbow", "kl_wrist"):
            assert visible(v, f"/{Q_REF.entity}") == [joint == "kl_elbow", joint == "kl_wrist"], v.name
        else:
            assert f"/{Q_REF.entity}" not in v.overrides and f"+ /{Q_REF.entity}" not in v.query, v.name


# -- (c) the comparison file -------------------------------------------------------------------


def _series_values(batches: list) -> tuple[np.ndarray, np.ndarray]:
    t, v = [], []
    for b in batches:
        if "Scalars:scalars" in b.schema.names and b.num_rows:
            t.append(pc.cast(b.column(TIMELINE), "int64").to_numpy())
            v.append(np.array(b.column("Scalars:scalars").to_pylist(), dtype=float))
    return np.concatenate(t), np.concatenate(v)


def _md_row(markdown: str, metric: str) -> list[str]:
    [line] = [ln for ln in markdown.splitlines() if ln.startswith(f"| {metric} |")]
    return [c.strip() for c in line.strip("|").split("|")][1:]


@pytest.fixture(scope="module")
def comparison(files, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("compare") / "both.rrd"
    return write_comparison(files["adaptive"], files["plain"], out, labels=("adaptive", "CT"), align="start")


def test_a_comparison_file_holds_both_runs_under_A_and_B(files, comparison) -> None:
    merged = rrd_entities(comparison)
    for prefix, source in (("A", files["adaptive"]), ("B", files["plain"])):
        original = rrd_entities(source)
        series = {e: b for e, b in original.items() if columns_of(b)}
        assert len(series) >= 9
        shift = min(first_time_ns(b) for b in series.values())
        for entity, batches in series.items():
            t0, v0 = _series_values(batches)
            t1, v1 = _series_values(merged[f"/{prefix}{entity}"])
            np.testing.assert_array_equal(v1, v0)
            np.testing.assert_array_equal(t1, t0 - shift)
        assert f"/{prefix}/{META_RUN}" in merged
    assert not any(e.startswith(("/adaptive/", "/plant/")) for e in merged)  # all under A/, B/


def test_a_comparison_file_s_metrics_name_both_runs_and_their_rms(files, comparison) -> None:
    merged = rrd_entities(comparison)
    [text] = [_one(b.column("TextDocument:text").to_pylist()[-1]) for b in merged[f"/{COMPARE_METRICS}"]]
    assert text.startswith("# adaptive against CT")
    assert "| metric | adaptive: adaptive.rrd | CT: plain.rrd |" in text
    assert _md_row(text, "RMS tracking error shoulder [deg]") == ["2", "3"]  # q trails the goal by 2 and 3 deg
    assert _md_row(text, "RMS tracking error elbow [deg]") == ["0.5", "1"]
    assert _md_row(text, "label") == ["adaptive", "CT-MPC"]
    assert _md_row(text, "QP fallbacks") == ["1", "1"]
    # the same table as compare_recordings gives
    doc = compare_recordings(files["adaptive"], files["plain"])
    assert format_comparison(doc, ("adaptive", "CT"), markdown=True) in text


def test_a_comparison_file_s_blueprint_shows_both_runs(comparison) -> None:
    bp = check_views_name_what_is_written(comparison, empty_ok={"/A/events", "/B/events"})  # experiments: none
    assert bp.tabs() == [TAB_NAMES["tracking"], TAB_NAMES["timing"]]
    tracking = bp.views_in_tab(TAB_NAMES["tracking"])
    assert [v.name.split(" [")[0] for v in tracking] == ["J1 shoulder", "J2 elbow"]
    for j, v in enumerate(tracking):
        assert set(v.query) == {"+ /A/plant/q_deg", "+ /B/plant/q_deg", "+ /A/goal/q_deg", "+ /B/goal/q_deg"}
        assert visible(v, "/A/plant/q_deg") == visible(v, "/B/plant/q_deg") == [k == j for k in range(2)]
        assert v.overrides["/A/plant/q_deg"]["SeriesLines:names"][j] == f"adaptive: q {JOINTS[j]}"
    metrics = bp.view("Metrics side by side")
    assert metrics.kind == "TextDocument" and metrics.origin == f"/{COMPARE_METRICS}"


def test_align_start_puts_both_first_samples_at_zero_and_none_keeps_the_sim_times(files, tmp_path) -> None:
    for align, starts in (("start", (0, 0)), ("none", (0, 5_000_000_000))):  # B's run began at t = 5 s
        out = write_comparison(files["adaptive"], files["plain"], tmp_path / f"{align}.rrd", align=align)
        merged = rrd_entities(out)
        for prefix, start in zip(("A", "B"), starts):
            assert first_time_ns(merged[f"/{prefix}/{Q.entity}"]) == start, (align, prefix)
            assert first_time_ns(merged[f"/{prefix}/{GOAL.entity}"]) == start, (align, prefix)
    with pytest.raises(ValueError, match="align"):
        write_comparison(files["adaptive"], files["plain"], tmp_path / "bad.rrd", align="end")


def test_comparing_a_live_run_with_an_experiment_keeps_the_events_aligned(live_file, tmp_path) -> None:
    from plant.catalog import load_model

    model = load_model("king-louie")
    experiment = write_experiment(tmp_path / "kl.rrd", joints=tuple(model.joint_names),
                                  inputs=tuple(model.input_names))
    out = write_comparison(experiment, live_file, tmp_path / "live-vs-experiment.rrd", labels=("exp", "live"))
    merged = rrd_entities(out)
    assert first_time_ns(merged[f"/B/{Q.entity}"]) == 0  # the live run began at t = 10 s
    goal_t = first_time_ns(merged[f"/B/{EVENTS}/goal"])
    assert goal_t == pytest.approx(0.5e9, abs=2e6)  # logged 0.5 s into the run
    bp = check_views_name_what_is_written(out, empty_ok={"/A/events"})  # the experiment has none
    assert {v.origin for v in bp.reachable_views() if v.kind == "TextLog"} == {"/A/events", "/B/events"}
    assert not any(e.startswith(("/B/king_louie_arm", f"/B/{TRANSFORMS}")) for e in merged)
    assert len(bp.views_in_tab(TAB_NAMES["tracking"])) == 4
    rows = {r["metric"]: (r["a"], r["b"]) for r in compare_recordings(experiment, live_file)["rows"]}
    assert rows["deadline misses"] == (None, 1)  # one tick of the live run was late
    assert rows["QP fallbacks"] == (1, None)
    assert rows["events: goal"] == (None, 1) and rows["events: gains"] == (None, 1)
    assert rows["samples"] == (N, 450)


# -- (d) softarm recordings compare ---------------------------------------------------------


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "console.cli", "recordings", *args],
                          cwd=REPO_ROOT, capture_output=True, text=True, timeout=120, check=False)


def _text_row(stdout: str, metric: str) -> list[str]:
    [line] = [ln for ln in stdout.splitlines() if ln.startswith(metric + " ")]
    return line[len(metric):].split()


def test_compare_prints_both_files_and_their_metrics(files) -> None:
    a, b = files["adaptive"], files["plain"]
    result = _cli("compare", str(a), str(b), "--viewer", "none")
    assert result.returncode == 0, result.stderr
    out = result.stdout
    assert f"A = {a}" in out and f"B = {b}" in out
    assert _text_row(out, "RMS tracking error shoulder [deg]") == ["2", "3"]
    assert _text_row(out, "RMS tracking error elbow [deg]") == ["0.5", "1"]
    assert _text_row(out, "label") == ["adaptive", "CT-MPC"]
    assert _text_row(out, "QP fallbacks") == ["1", "1"]
    assert "Traceback" not in result.stderr


def test_compare_json_has_the_rows_and_both_sides(files) -> None:
    a, b = files["adaptive"], files["plain"]
    result = _cli("compare", "--json", str(a), str(b))
    assert result.returncode == 0, result.stderr
    doc = json.loads(result.stdout)
    rows = {r["metric"]: (r["a"], r["b"]) for r in doc["rows"]}
    assert rows["RMS tracking error shoulder [deg]"] == pytest.approx((2.0, 3.0), abs=1e-9)
    assert rows["RMS tracking error elbow [deg]"] == pytest.approx((0.5, 1.0), abs=1e-9)
    assert rows["samples"] == (N, N)
    assert doc["a"]["path"] == str(a) and doc["b"]["path"] == str(b)
    assert doc["comparison_file"] is None  # --json: no viewer, no file unless --out


def test_compare_out_writes_the_comparison_file(files, tmp_path) -> None:
    out = tmp_path / "sub" / "cmp.rrd"
    result = _cli("compare", str(files["adaptive"]), str(files["plain"]), "--viewer", "none", "--out", str(out),
                  "--labels", "ad,ct")
    assert result.returncode == 0, result.stderr
    assert str(out) in result.stdout and out.is_file()
    assert _text_row(result.stdout, "RMS tracking error shoulder [deg]") == ["2", "3"]
    merged = rrd_entities(out)
    assert f"/A/{Q.entity}" in merged and f"/B/{Q.entity}" in merged
    text = _one(merged[f"/{COMPARE_METRICS}"][-1].column("TextDocument:text").to_pylist()[-1])
    assert "# ad against ct" in text


def test_compare_refuses_a_file_that_is_not_a_recording(files, tmp_path) -> None:
    garbage = tmp_path / "garbage.rrd"
    garbage.write_bytes(b"\x00\x01 this is not a rerun recording at all \xff" * 20)
    for args, says, bad in (((str(files["adaptive"]), str(garbage)), "not a rerun recording", garbage),
                            ((str(garbage), str(files["adaptive"]), "--json"), "not a rerun recording", garbage),
                            ((str(files["adaptive"]), str(tmp_path / "missing.rrd")), "no such file",
                             tmp_path / "missing.rrd")):
        result = _cli("compare", *args, "--viewer", "none")
        assert result.returncode == 2, (args, result.stdout, result.stderr)
        assert "Traceback" not in result.stderr
        assert result.stderr.startswith(f"softarm recordings compare: {bad}: {says}"), result.stderr
        assert result.stdout == ""  # no table, no JSON of half a comparison
    result = _cli("compare", str(files["adaptive"]), str(files["plain"]), "--viewer", "none", "--labels", "one")
    assert result.returncode == 2 and "--labels" in result.stderr and "Traceback" not in result.stderr
