"""Cases as Foxglove scenes (issue 16, item 1), read back with the plain ``mcap`` reader."""

from __future__ import annotations

import io
import json
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader

from drarl_sumo.cli import main
from drarl_sumo.errors import ConfigError
from drarl_sumo.foxglove import REASON_RGBA, Clouds, cloud_points, export_foxglove, read_export, render_export
from drarl_sumo.mcap_io import read_case
from drarl_sumo.reasons import ObjectReason, ReasonRecord
from drarl_sumo.sim.netgeom import lane_shapes

SAMPLE = next((Path(__file__).resolve().parents[1] / "scenarios/samples/cut_in/cases").glob("*.mcap"))
ONSET = 48.4  # the sample's reason (drarl reason, the default settings)


@pytest.fixture(scope="module")
def case():
    return read_case(SAMPLE)


def _reason(case) -> ReasonRecord:
    obj = ObjectReason(id="bg_veh24", kind="vehicle", b_time=ONSET, d_time=case.disengagement_time,
                       min_e=1e-100, distance_m=13.9)  # fmt: skip
    return ReasonRecord(case_id=case.case_id, file=str(SAMPLE), verdict="policy_failure",
                        d_time=case.disengagement_time, objects=(obj,), reactions=())  # fmt: skip


@pytest.fixture(scope="module")
def export(case, tmp_path_factory):
    return export_foxglove(case, tmp_path_factory.mktemp("fx") / "case.mcap", _reason(case))


def _messages(path: Path):
    reader = make_reader(io.BytesIO(path.read_bytes()))
    summary = reader.get_summary()
    schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    encodings = {c.topic: c.message_encoding for c in summary.channels.values()}
    return schemas, encodings, list(reader.iter_messages(log_time_order=True))


def test_the_export_has_foxglove_schemas_and_one_scene_per_frame(case, export):
    schemas, encodings, messages = _messages(export)
    assert schemas["/foxglove/scene"].name == "foxglove.SceneUpdate"
    assert schemas["/foxglove/map"].name == "foxglove.SceneUpdate"
    assert schemas["/foxglove/tf"].name == "foxglove.FrameTransform"
    for topic in ("/foxglove/scene", "/foxglove/map", "/foxglove/tf"):
        assert schemas[topic].encoding == "protobuf"
        assert encodings[topic] == "protobuf"
    counts: dict[str, int] = {}
    for _, channel, _ in messages:
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
    T = case.num_frames
    assert counts == {"/ego": T, "/object_table": 1, "/objects": T, "/disengagement": 1,
                      "/foxglove/map": 1, "/foxglove/scene": T, "/foxglove/tf": T}  # fmt: skip


def test_log_times_are_on_the_cases_real_clock(case, export):
    _, _, messages = _messages(export)
    clock = datetime.fromisoformat(case.created_at).timestamp()
    first = messages[0][2].log_time
    assert first == round((clock + float(case.t[0])) * 1e9)
    assert (
        datetime.fromtimestamp(first / 1e9).year == datetime.fromisoformat(case.created_at).year
    )  # not 1970


def test_each_scene_holds_the_ego_and_the_frames_objects_and_the_reason_turns_magenta(case, export):
    _, _, messages = _messages(export)
    scenes = [SceneUpdate.FromString(m.data) for _, c, m in messages if c.topic == "/foxglove/scene"]
    tfs = [FrameTransform.FromString(m.data) for _, c, m in messages if c.topic == "/foxglove/tf"]
    row = case.objects.ids.index("bg_veh24")
    for k in (0, case.frame_index(ONSET) - 5, case.frame_index(ONSET) + 5, case.num_frames - 1):
        scene = scenes[k]
        ids = [e.id for e in scene.entities]
        present = [case.objects.ids[i] for i in np.flatnonzero(case.objects.valid[:, k])]
        assert ids == ["ego", *present]
        assert scene.deletions[0].type == scene.deletions[0].ALL  # the last frame's boxes go
        ego = scene.entities[0].cubes[0]
        assert ego.pose.position.x == pytest.approx(case.ego.x[k])
        assert tfs[k].translation.y == pytest.approx(case.ego.y[k])
        if case.objects.valid[row, k]:
            entity = scene.entities[ids.index("bg_veh24")]
            c = entity.cubes[0].color
            is_magenta = (c.r, c.g, c.b, c.a) == pytest.approx(REASON_RGBA)
            assert is_magenta == (float(case.t[k]) >= ONSET)
            assert ("(reason)" in entity.texts[0].text) == is_magenta
    net_map = SceneUpdate.FromString(next(m.data for _, c, m in messages if c.topic == "/foxglove/map"))
    lanes = [shape for shape in lane_shapes(case.net) if len(shape.points) >= 2]
    assert len(net_map.entities[0].lines) == len(lanes) >= 8  # every lane of the net, as a line loop


def test_the_export_is_still_the_case(case, export):
    again = read_case(export)
    assert again.case_id == case.case_id
    assert np.array_equal(again.objects.x, case.objects.x, equal_nan=True)
    assert np.array_equal(again.t, case.t)


def test_a_reason_of_another_case_is_refused(case, tmp_path):
    other = ReasonRecord(case_id="case-0000000000000000", file="x", verdict="casual", d_time=1.0,
                         objects=(), reactions=())  # fmt: skip
    with pytest.raises(ConfigError, match="not"):
        export_foxglove(case, tmp_path / "x.mcap", other)


def test_the_commands(case, tmp_path, capsys):
    reasons = tmp_path / "reasons.jsonl"
    reasons.write_text(json.dumps(_reason(case).to_json()) + "\n")
    out, png = tmp_path / "out.mcap", tmp_path / "scene.png"
    assert main(["case", "export", str(SAMPLE), "--foxglove", str(out), "--reasons", str(reasons),
                 "--png", str(png)]) == 0  # fmt: skip
    said = capsys.readouterr().out
    assert f"/foxglove/scene {case.num_frames}" in said
    assert png.stat().st_size > 10_000
    assert render_export(out, tmp_path / "again.png", at_s=1.0).is_file()
    empty = tmp_path / "empty.jsonl"
    empty.write_text("")
    assert main(["case", "export", str(SAMPLE), "--foxglove", str(out), "--reasons", str(empty)]) == 2
    assert "no reason for case" in capsys.readouterr().err


def test_reason_writes_the_scene_with_its_overlay(tmp_path, capsys):
    mild = next((SAMPLE.parents[2] / "pedestrian_rush_mild" / "cases").glob("*.mcap"))
    assert main(["reason", str(mild), "--json", "--foxglove", str(tmp_path / "fx")]) == 0
    found = json.loads(capsys.readouterr().out)
    export = tmp_path / "fx" / f"{found['case_id']}.foxglove.mcap"
    _, _, messages = _messages(export)
    last = [SceneUpdate.FromString(m.data) for _, c, m in messages if c.topic == "/foxglove/scene"][-1]
    labels = {e.id: e.texts[0].text for e in last.entities if e.texts}
    for obj in found["objects"]:  # each reason the command found is marked in the scene
        assert labels[obj["id"]] == f"{obj['id']} (reason)"
    assert found["objects"]
    exported = read_export(export)  # with the predicted clouds, 100 points a tested pair
    sizes = [len(cloud_points(c)) for c in exported["predictions"].values()]
    assert len(sizes) == exported["counts"]["/foxglove/scene"]
    assert max(sizes) > 0
    assert all(n % 100 == 0 for n in sizes)


def _clouds(case) -> Clouds:
    """Two tested pairs at frame 10 (one OOD), one at frame 11, 7 samples each, known positions."""
    rows = np.array([case.objects.ids.index("bg_veh24"), 0, 0])
    time = case.t[[10, 10, 11]]
    samples = np.arange(3 * 7 * 2, dtype=np.float32).reshape(3, 7, 2) + 100.0
    real = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    return Clouds(rows, time, samples, real, e=np.array([1e-9, 0.4, 0.2]), e_o=1e-3)


def test_the_clouds_are_the_predicted_positions_of_each_frames_pairs(case, tmp_path):
    clouds = _clouds(case)
    out = export_foxglove(case, tmp_path / "clouds.mcap", _reason(case), clouds=clouds)
    schemas, encodings, _ = _messages(out)
    assert schemas["/foxglove/predictions"].name == "foxglove.PointCloud"
    assert encodings["/foxglove/predictions"] == "protobuf"
    found = read_export(out)
    assert found["counts"]["/foxglove/predictions"] == case.num_frames  # an empty cloud clears the last
    by_frame = [found["predictions"][ns] for ns, _ in found["scenes"]]
    assert [len(cloud_points(c)) for c in by_frame[9:13]] == [0, 14, 7, 0]
    pts = cloud_points(by_frame[10])
    assert np.array_equal(np.stack([pts["x"], pts["y"]], -1), clouds.samples[:2].reshape(-1, 2))
    magenta = tuple(round(255 * c) for c in REASON_RGBA[:3])
    colours = [tuple(int(v) for v in (q["red"], q["green"], q["blue"])) for q in pts]
    assert colours[:7] == [magenta] * 7  # the OOD pair (e = 1e-9 < e_o)
    assert magenta not in colours[7:]
    assert pts["log10_e"][0] == pytest.approx(-9.0)
    scene = found["scenes"][10][1]
    real = {e.id: e for e in scene.entities if e.spheres}
    assert set(real) == {"bg_veh24@t+gamma", f"{case.objects.ids[0]}@t+gamma"}
    sphere = real["bg_veh24@t+gamma"].spheres[0]
    assert (sphere.pose.position.x, sphere.pose.position.y) == (1.0, 2.0)
    assert real["bg_veh24@t+gamma"].metadata[0].value == "1e-09"
    read_case(out)  # still the case
    assert render_export(out, tmp_path / "clouds.png", at_s=float(case.t[10] - case.t[0])).is_file()


def test_clouds_need_kept_samples(case):
    from types import SimpleNamespace

    c = _clouds(case)
    scores = SimpleNamespace(object_row=c.object_row, time=c.time, samples=None, real=c.real, e=c.e)
    with pytest.raises(ValueError, match="keep_samples"):
        Clouds.of(SimpleNamespace(scores=scores, config=SimpleNamespace(e_o=1e-3)))
    kept = Clouds.of(SimpleNamespace(scores=SimpleNamespace(**{**vars(scores), "samples": c.samples}),
                                     config=SimpleNamespace(e_o=1e-3)), points=3)  # fmt: skip
    assert kept.samples.shape == (3, 3, 2)


def test_an_export_too_large_to_be_a_case_is_refused(case, tmp_path):
    """The Foxglove channels hold more bytes than the case's own: under limits the case fits
    but its export does not, the export says so instead of writing a file no reader takes."""
    import dataclasses

    from drarl_sumo.cases import DEFAULT_LIMITS

    # the sample's chunks hold 0.78 MB of JSON; its scene another 1.3 MB
    tight = dataclasses.replace(DEFAULT_LIMITS, max_decoded_bytes=1_100_000)
    read_case(SAMPLE, limits=tight)  # the case itself fits
    with pytest.raises(ConfigError, match="would not be a valid case"):
        export_foxglove(case, tmp_path / "big.mcap", limits=tight)
    assert not (tmp_path / "big.mcap").exists()
