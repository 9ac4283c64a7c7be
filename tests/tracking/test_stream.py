"""The LED stream written by the demo, read back with the official mcap reader and checked against its schemas."""

from __future__ import annotations

import base64
import io
import json
import tomllib

import cv2
import jsonschema
import mrcal
import numpy as np
import pytest
from mcap.reader import make_reader

from mechanical.rig import parse_rig
from ocusim.config import apply, load_config
from ocusim.demo import run_demo


@pytest.fixture(scope="module")
def demo_stream(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    config = apply(load_config(None), {"demo": {"duration_s": 0.6, "images_every_s": 0.2, "seed": 7}})
    result = run_demo(config, out, {"command": "test"})
    return result.stream


def test_official_reader_and_schemas(demo_stream):
    with open(demo_stream, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert reader.get_header().profile == "ocusim"
        topics = {c.topic for c in summary.channels.values()}
        assert topics == {"/truth/leds", "/controls", "/events"} | {f"/cameras/{i}/{k}" for i in range(3)
                                                                     for k in ("spots", "image")}
        counts: dict[str, int] = {}
        frames: dict[str, list[int]] = {}
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            msg = json.loads(message.data)
            jsonschema.validate(msg, json.loads(schema.data))
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic.endswith("/image"):
                assert schema.name == "foxglove.CompressedImage" and msg["format"] == "png"
                img = cv2.imdecode(np.frombuffer(base64.b64decode(msg["data"]), np.uint8), cv2.IMREAD_UNCHANGED)
                assert img.shape == (1024, 1280) and img.dtype == np.uint16
                t = msg["timestamp"]["sec"] + msg["timestamp"]["nsec"] * 1e-9
                assert message.log_time == round(t * 1e9)
            else:
                assert message.log_time == round(msg["t"] * 1e9)  # the log time equals t
                if "frame" in msg:
                    frames.setdefault(channel.topic, []).append(msg["frame"])
    assert counts["/cameras/0/spots"] == 150 and counts["/truth/leds"] == 150
    assert counts["/cameras/2/image"] == 3
    for topic, f in frames.items():
        assert f == list(range(150)), topic


def test_attachments_make_the_stream_self_contained(demo_stream, rig):
    with open(demo_stream, "rb") as f:
        reader = make_reader(f)
        attachments = {a.name: a.data for a in reader.iter_attachments()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert set(attachments) == {"rig.toml", "cameras/0.cameramodel", "cameras/1.cameramodel", "cameras/2.cameramodel",
                                "config.toml", "maneuver.toml"}
    doc = tomllib.loads(attachments["rig.toml"].decode())
    assert doc["eye"]["radius_mm"] == rig.eye_radius_mm
    assert [c["model"] for c in doc["cameras"]] == [f"cameras/{i}.cameramodel" for i in range(3)]
    for i in range(3):
        model = mrcal.cameramodel(io.StringIO(attachments[f"cameras/{i}.cameramodel"].decode()))
        np.testing.assert_allclose(model.rt_cam_ref(), rig.cameras[i].model.rt_cam_ref())
    texts = {k: v.decode() for k, v in attachments.items() if k.endswith(".cameramodel")}
    again = parse_rig(attachments["rig.toml"].decode(), demo_stream.parent / "rig.toml", model_texts=texts)
    assert again.to_toml() == rig.to_toml()
    assert meta["ocusim"]["command"] == "test"


def test_spots_are_the_truth_projected(demo_stream, rig):
    """Each spot lies within 0.1 px of mrcal's projection of one true LED visible to that camera."""
    truth, spots = {}, {}
    with open(demo_stream, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            msg = json.loads(message.data)
            if channel.topic == "/truth/leds":
                truth[msg["frame"]] = msg
            elif channel.topic.endswith("/spots"):
                spots[(int(channel.topic.split("/")[2]), msg["frame"])] = np.array(msg["spots"]).reshape(-1, 4)
    for (cam, frame), s in spots.items():
        model = rig.cameras[cam].model
        visible = [n for n, cams in truth[frame]["visible"].items() if cam in cams]
        assert len(s) == len(visible)
        p = np.array([truth[frame]["leds"][n] for n in visible])
        q = mrcal.project(mrcal.transform_point_rt(model.rt_cam_ref(), p), *model.intrinsics())
        d = np.linalg.norm(s[:, None, :2] - q[None], axis=2)
        assert np.all(d.min(axis=1) < 0.1)
        assert np.all(s[:, 2] > 0) and np.all(s[:, 3] >= 1)


def test_spots_are_written_as_the_numbers_given_whatever_their_array(tmp_path):
    """Every value in the message is the float64 of the one given, whatever the input's dtype, layout or shape: an
    empty exposure, integers, float32, a strided view, -0.0, the smallest subnormal and the largest double, a (2, 4)
    list; each message's bytes are json's own text of those numbers (the official reader reads them back)."""
    from tracking.stream import StreamWriter

    rng = np.random.default_rng(3)
    cases = [np.zeros((0, 4)), [], np.array([[1, 2, 3, 4]], dtype=np.int64), np.uint16([[65535, 0, 1, 2]]),
             np.array([[-0.0, 0.0, 5e-324, 1.7976931348623157e308]]),
             np.array([[0.1, 0.2, 0.3, 1e-7]], dtype=np.float32), [[1.5, 2.5, 3.5, 4.5], [6, 7, 8, 9]],
             rng.normal(size=(10, 8))[:, ::2], np.asfortranarray(rng.normal(size=(5, 4))) * 1e12]
    path = tmp_path / "s.mcap"
    with StreamWriter(path, "[eye]\n", {"cameras/0.cameramodel": "x"}, {"command": "test"}) as w:
        for frame, spots in enumerate(cases):
            w.spots(0, frame, frame / 250.0, spots)
    with open(path, "rb") as f:
        messages = [m for _, _, m in make_reader(f).iter_messages(topics=["/cameras/0/spots"])]
    assert len(messages) == len(cases)
    for frame, (spots, m) in enumerate(zip(cases, messages, strict=True)):
        want = [[float(np.float64(x)) for x in row] for row in np.asarray(spots, dtype=np.float64).reshape(-1, 4)]
        assert m.data == json.dumps({"frame": frame, "t": frame / 250.0, "spots": want},
                                    separators=(",", ":")).encode()
        got = np.array(json.loads(m.data)["spots"], dtype=np.float64).reshape(-1, 4)
        np.testing.assert_array_equal(got, np.asarray(spots, dtype=np.float64).reshape(-1, 4))
        assert np.array_equal(np.signbit(got), np.signbit(np.asarray(spots, dtype=np.float64).reshape(-1, 4)))
