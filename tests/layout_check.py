"""Does a Foxglove layout's every message path and frame exist in an MCAP file (or a live stream's channels)?

A path ``/topic.field.sub`` resolves when the topic's channel definition (the ros2msg text Foxglove
itself parses) has ``field`` and its type has ``sub``, ending on a number; and the decoded messages
carry finite values there. The 3D panel's frames must be child frames of ``/tf`` under the frame it
follows.
"""
from __future__ import annotations

import re

import numpy as np

from fusion.foxglove_layout import TRUTH_FRAMES, TRUTH_TOPICS, named_frames, named_paths
from logs.mcap_walk import scan_mcap
from logs.topics import decode_topic

NUMERIC = {"float64", "float32", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64"}


def msgdef_sections(text: str) -> dict:
    """ros2msg text -> {type name ('' for the top one): {field: type}} (constants and comments dropped)."""
    sections, name = {"": {}}, ""
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line or line.startswith("==="):
            continue
        if line.startswith("MSG: "):
            name = line[5:].strip()
            sections[name] = {}
            continue
        typ, field = line.split()[:2]
        if "=" not in field:
            sections[name][field] = typ
    return sections


def resolve(text: str, fields: list[str]) -> str:
    """The primitive type at ``fields`` in the definition; AssertionError naming the step that fails."""
    secs = msgdef_sections(text)
    sec, typ = secs[""], None
    for f in fields:
        assert sec is not None and f in sec, (fields, f, sorted(sec or {}))
        typ = sec[f]
        base = re.sub(r"\[\d*\]$", "", typ)
        # a type named without its package (ROS allows it inside one package) matches by its last part
        sec = secs.get(base) or next((v for k, v in secs.items() if k and k.split("/")[-1] == base.split("/")[-1]),
                                     None)
    return typ


def check_file(path, lay: dict, frame: str, truth: bool) -> None:
    """Every path and frame of ``lay`` in the MCAP at ``path`` (those needing truth only when ``truth``)."""
    scan = scan_mcap(path)
    topics = scan.topics()
    for p in named_paths(lay):
        topic, *fields = p.split(".")
        if topic in TRUTH_TOPICS and not truth:
            assert topic not in topics, (p, "truth topic in a file without truth")
            continue
        assert topic in topics, (p, sorted(topics))
        cd = topics[topic][0]
        assert resolve(cd.schema.data.decode(), fields) in NUMERIC, p
        d = decode_topic(scan, topic, cd.schema_name, "layout")
        v = np.asarray(d[fields[0]], dtype=float)           # decode flattens one level: vector -> (n, 3)
        if len(fields) > 1:
            v = v[:, "xyz".index(fields[1])]
        assert len(v) and np.isfinite(v).any(), p
    for topic in lay["configById"]["3D!satfusion"]["topics"]:
        assert topic in topics
    tf = decode_topic(scan, "/tf", topics["/tf"][0].schema_name, "layout")
    want = {f for f in named_frames(lay) if truth or f not in TRUTH_FRAMES}
    assert set(tf["child_frame_id"]) == want and set(tf["frame_id"]) == {frame}, (set(tf["child_frame_id"]), want)
