"""Differential transfer (A7): round trips, operator edits, corrupt / truncated / out-of-order bytes."""
import math
import struct
import zlib

import pytest
import torch

from env3d_torch import Frames
from env3d_torch.maps import GeometricMap, PointMap, apply_changes, decode_message, encode_changes, encode_point_delta
from env3d_torch.maps.transfer import MAGIC

from test_maps_geometric import I4, N_WALL, cyl_hull, cyl_seg, make_room, plane_seg, pose, rect_xy
from test_maps_point import K_small, wall_depth

F64 = torch.float64


def robot_map():
    gm = make_room()
    o = (0.5, -0.2, 1.0)
    gm.insert([cyl_seg(I4, o, 0.05, cyl_hull(o, 0.05, -2.5, -0.6, -0.2, 0.0), color=(1.0, 0.5, 0.0))], I4, 1.0)
    return gm


def assert_same(a: GeometricMap, b: GeometricMap, tol=2e-4):
    assert [e.id for e in a.entries] == [e.id for e in b.entries]
    for x, y in zip(a.entries, b.entries):
        assert x.cls == y.cls and x.n_fusions == y.n_fusions
        assert x.area == pytest.approx(y.area)
        for k in x.params:
            assert torch.allclose(x.params[k], y.params[k], atol=1e-9), k
        assert len(x.hull) == len(y.hull)
        for p, q in zip(x.hull, y.hull):
            assert p.outer.shape == q.outer.shape and (p.outer - q.outer).abs().max() < tol
        if x.color is not None:
            assert (x.color - y.color).abs().max() <= 0.5 / 255 + 1e-9


def test_full_and_differential_roundtrip():
    robot = robot_map()
    op = GeometricMap(id_start=1_000_000)
    full = encode_changes(robot, 0)
    assert full[:4] == MAGIC
    info = apply_changes(op, full)
    assert info["added"] == len(robot)
    assert_same(robot, op)
    v = robot.version
    # grow the wall, add a plane, bridge nothing
    robot.insert([plane_seg(I4, N_WALL, 2.0, rect_xy(0.5, 1.5, -1, 0)),
                  plane_seg(I4, (1.0, 0, 0), 1.0, torch.tensor([[-1, 0, 0], [-1, -1, 0], [-1, -1, 1], [-1, 0, 1.0]], dtype=F64))], I4, 2.0)
    diff = encode_changes(robot, v)
    assert len(diff) < len(full)
    info = apply_changes(op, diff)
    assert info["changed"] == 1 and info["added"] == 1
    assert_same(robot, op)
    assert op.remote_version == robot.version


def test_unchanged_hull_is_not_resent():
    robot = robot_map()
    op = GeometricMap()
    apply_changes(op, encode_changes(robot, 0))
    v = robot.version
    robot.insert([plane_seg(I4, N_WALL, 2.0, rect_xy(-0.5, 0.5, -1.5, -0.5))], I4, 3.0)  # inside the wall
    kind, pl = decode_message(encode_changes(robot, v))
    assert len(pl["chg"]) == 1 and "h" not in pl["chg"][0]
    apply_changes(op, encode_changes(robot, v))
    assert_same(robot, op)
    assert op.get(3).n_fusions == 2


def test_operator_edits_by_id_roundtrip():
    robot = robot_map()
    op = GeometricMap(id_start=1_000_000)
    apply_changes(op, encode_changes(robot, 0))
    v_op = op.version
    op.delete(1)
    op.move(2, pose(None, (0.0, -0.1, 0.0)))
    op.relabel(3, "other")
    new = op.get(2).copy()
    new.id = -1
    nid = op.add(new)
    assert nid == 1_000_000
    msg = encode_changes(op, v_op)
    with pytest.raises(ValueError, match="version"):
        apply_changes(robot, msg)  # strict: the robot never received operator version v_op
    apply_changes(robot, msg, strict=False)
    assert 1 not in robot
    assert float(robot.get(2).params["d"]) == pytest.approx(-0.85)
    assert str(robot.get(3).cls) == "other"
    assert nid in robot
    assert_same(robot, op)
    # the robot keeps mapping in its own id range; deleted ids are not reused
    ids = robot.insert([plane_seg(I4, (1.0, 0, 0), 1.0, torch.tensor([[-1, 0, 0], [-1, -1, 0], [-1, -1, 1], [-1, 0, 1.0]], dtype=F64))], I4)
    assert ids == [5]


def snapshot(m: GeometricMap):
    return (m.to_json(decimals=None), m.version, m.remote_version)


def test_corrupt_truncated_and_wrong_bytes_leave_map_unchanged():
    robot = robot_map()
    op = GeometricMap()
    apply_changes(op, encode_changes(robot, 0))
    v = robot.version
    robot.insert([plane_seg(I4, N_WALL, 2.0, rect_xy(0.5, 1.5, -1, 0))], I4, 2.0)
    robot.delete(1)
    msg = encode_changes(robot, v)
    before = snapshot(op)
    bad = []
    for pos in range(0, len(msg), max(1, len(msg) // 60)):
        b = bytearray(msg)
        b[pos] ^= 0x5A
        bad.append(bytes(b))
    bad += [msg[:n] for n in (0, 3, 15, 16, len(msg) // 2, len(msg) - 1)]
    bad += [msg + b"\x00", b"XXXX" + msg[4:]]
    for b in bad:
        with pytest.raises(ValueError, match="data"):
            apply_changes(op, b)
        assert snapshot(op) == before
    # a well-framed message whose payload is not a valid update
    for payload in (b"\xc1", b"\x93\x01\x02\x03", zlib.compress(b"junk")):
        flags = 1 if payload.startswith(b"x") else 0
        framed = struct.pack("<4sBBBBII", MAGIC, 1, 1, flags, 0, len(payload), zlib.crc32(payload)) + payload
        with pytest.raises(ValueError, match="data"):
            apply_changes(op, framed)
        assert snapshot(op) == before
    # out of order: an update from a later version than the receiver has
    robot.insert([plane_seg(I4, N_WALL, 2.0, rect_xy(3, 4, -1, 0))], I4)
    later = encode_changes(robot, robot.version - 1)
    with pytest.raises(ValueError, match="version"):
        apply_changes(op, later)
    assert snapshot(op) == before
    with pytest.raises(TypeError, match="data"):
        apply_changes(op, "text")
    apply_changes(op, msg)  # the good one still applies
    assert 1 not in op


def test_point_map_delta_roundtrip_and_corruption():
    K = K_small()
    robot = PointMap(voxel=0.02, miss_limit=1)
    op = PointMap(voxel=0.02)
    fr = Frames.from_depth(wall_depth(box=(8, 20, 12, 28, 1.0)), K, color=torch.rand(1, 3, 30, 40))
    robot.integrate(fr, I4)
    m0 = encode_point_delta(robot, 0)
    apply_changes(op, m0)
    assert torch.equal(op.keys, robot.keys)
    assert (op.colors() - robot.colors()).abs().max() <= 0.5 / 255 + 1e-6
    v = robot.version
    robot.carve(wall_depth()[0, 0], K, I4)
    robot.integrate(Frames.from_depth(wall_depth(), K), I4)
    m1 = encode_point_delta(robot, v)
    before = op.keys
    for b in (m1[:-3], m1[:10], bytes([m1[0] ^ 1]) + m1[1:], m1[:20] + bytes([m1[20] ^ 0xFF]) + m1[21:]):
        with pytest.raises(ValueError, match="data"):
            apply_changes(op, b)
        assert torch.equal(op.keys, before)
    with pytest.raises(ValueError, match="GeometricMap|PointMap"):
        apply_changes(GeometricMap(), m1)
    with pytest.raises(ValueError, match="voxel"):
        apply_changes(PointMap(voxel=0.05), m0)
    apply_changes(op, m1)
    assert torch.equal(op.keys, robot.keys)
    # keys compress well: far below 8 bytes per voxel
    assert len(m0) < 8 * robot.num_voxels


def test_empty_map_messages():
    a, b = GeometricMap(), GeometricMap()
    info = apply_changes(b, encode_changes(a, 0))
    assert info["added"] == 0 and len(b) == 0
    p, q = PointMap(), PointMap()
    apply_changes(q, encode_point_delta(p, 0))
    assert q.num_voxels == 0
