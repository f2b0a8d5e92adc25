"""Differential transfer of the hybrid map (A7): compact, checked binary messages (no pickle).

Both sides hold a full model; the robot sends only what changed since the version the
operator last applied. A message is a 16-byte little-endian header followed by a msgpack
payload (optionally zlib-compressed)::

    offset size field
    0      4    magic b"E3DT"
    4      1    format version (1)
    5      1    kind: 1 = geometric-map changes, 2 = point-map delta
    6      1    flags: bit 0 = payload is zlib-compressed
    7      1    reserved (0)
    8      4    payload length in bytes (uint32)
    12     4    CRC32 of the payload bytes as sent (uint32, zlib.crc32)

See ``docs/transfer_format.md`` for the payload layout. Decoding checks the header, the
length, the CRC, the msgpack structure and every field's type and shape before anything is
applied, so corrupt or truncated bytes raise ``ValueError`` and leave the map unchanged.
"""
from __future__ import annotations

import struct
import zlib
from typing import Any

import msgpack
import numpy as np
import torch

from ..types import SurfaceClass
from .geometric_map import GeometricMap, MapEntry, Polygon3D, _validate_entry
from .point_map import PointMap

__all__ = [
    "MAGIC", "FORMAT_VERSION", "encode_changes", "encode_point_delta", "decode_message", "apply_changes",
]

MAGIC = b"E3DT"
FORMAT_VERSION = 1
KIND_GK = 1
KIND_PK = 2
_HDR = struct.Struct("<4sBBBBII")
_MAX_PAYLOAD = 1 << 30
_F64 = torch.float64
_PLANE = ("normal", "d", "centroid")
_CYL = ("axis", "origin", "radius", "height", "ref")
_SIZES = {"normal": 3, "d": 1, "centroid": 3, "axis": 3, "origin": 3, "radius": 1, "height": 2, "ref": 3}


# ============================================================================ framing
def _frame(kind: int, payload: dict, compress: bool) -> bytes:
    body = msgpack.packb(payload, use_bin_type=True)
    flags = 0
    if compress:
        z = zlib.compress(body, 6)
        if len(z) < len(body):
            body, flags = z, 1
    return _HDR.pack(MAGIC, FORMAT_VERSION, kind, flags, 0, len(body), zlib.crc32(body) & 0xFFFFFFFF) + body


def decode_message(data: bytes) -> tuple[int, dict]:
    """Check and unpack a message. Returns ``(kind, payload dict)``.

    Raises:
        TypeError: ``data`` is not bytes.
        ValueError: too short, wrong magic / version / kind, length mismatch (truncated or
            trailing bytes), CRC mismatch, undecodable payload.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise TypeError(f"data must be bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) < _HDR.size:
        raise ValueError(f"data: truncated message ({len(data)} bytes, header needs {_HDR.size})")
    magic, ver, kind, flags, _res, n, crc = _HDR.unpack_from(data)
    if magic != MAGIC:
        raise ValueError(f"data: bad magic {magic!r} (expected {MAGIC!r}); not an env3d transfer message")
    if ver != FORMAT_VERSION:
        raise ValueError(f"data: unsupported format version {ver} (this reader knows {FORMAT_VERSION})")
    if kind not in (KIND_GK, KIND_PK):
        raise ValueError(f"data: unknown message kind {kind}")
    if flags & ~1:
        raise ValueError(f"data: unknown flags {flags:#x}")
    body = data[_HDR.size:]
    if len(body) != n:
        raise ValueError(f"data: payload length {len(body)} does not match the header ({n}); truncated or padded message")
    if zlib.crc32(body) & 0xFFFFFFFF != crc:
        raise ValueError("data: CRC32 mismatch; the message is corrupt")
    try:
        if flags & 1:
            d = zlib.decompressobj()
            body = d.decompress(body, _MAX_PAYLOAD)
            if d.unconsumed_tail:
                raise ValueError("payload too large")
        payload = msgpack.unpackb(body, raw=False, strict_map_key=True, use_list=True,
                                  max_bin_len=_MAX_PAYLOAD, max_str_len=1 << 20)
    except Exception as ex:  # msgpack raises several exception types
        raise ValueError(f"data: payload cannot be decoded ({type(ex).__name__}: {ex})") from None
    if not isinstance(payload, dict):
        raise ValueError("data: payload must be a map")
    return kind, payload


# ============================================================================ geometric map
def _enc_floats(x, dtype=np.float32) -> bytes:
    return np.asarray(x, dtype=np.float64).astype(dtype).astype(f"<{np.dtype(dtype).str[1:]}").tobytes()


def _enc_hull(e: MapEntry) -> dict:
    """Hull points quantised to int16 around an anchor (step chosen per entry, <= 0.1 mm for
    hulls within 3.2 m of the anchor)."""
    rings = [[p.outer] + list(p.holes) for p in e.hull]
    pts = torch.cat([r for rs in rings for r in rs]).numpy()
    anchor = pts.mean(0)
    ext = float(np.abs(pts - anchor).max()) if pts.size else 0.0
    q = max(1e-4, ext / 32000.0)
    qi = np.round((pts - anchor) / q).astype("<i2")
    return {"o": _enc_floats(anchor, np.float64), "q": float(q), "n": [[int(r.shape[0]) for r in rs] for rs in rings], "d": qi.tobytes()}


def _enc_entry(e: MapEntry, with_hull: bool) -> dict:
    keys = _PLANE if "normal" in e.params else _CYL
    out = {
        "i": int(e.id), "c": int(e.cls), "k": 0 if keys is _PLANE else 1,
        "p": _enc_floats(np.concatenate([e.params[k].reshape(-1).numpy() for k in keys]), np.float64 if keys is _PLANE else np.float64),
        "w": float(e.weight), "f": int(e.n_fusions), "a": float(e.area),
        "t": [float(e.first_seen), float(e.last_seen)],
    }
    if e.color is not None:
        out["col"] = bytes(np.clip(np.round(e.color.numpy() * 255), 0, 255).astype(np.uint8).tobytes())
    if with_hull:
        out["h"] = _enc_hull(e)
    return out


def encode_changes(m: GeometricMap, since: int = 0, compress: bool = True) -> bytes:
    """Encode the changes of a geometric map since version ``since`` (0 = the whole map).

    Added entries carry their hull; changed entries carry it only when the hull changed after
    ``since`` (otherwise only parameters, weight, colour and timestamps).
    """
    if not isinstance(m, GeometricMap):
        raise TypeError(f"m must be a GeometricMap, got {type(m).__name__}")
    added, changed, removed = m.changes_since(since)
    payload = {
        "from": int(since), "to": int(m.version),
        "add": [_enc_entry(e, True) for e in added],
        "chg": [_enc_entry(e, e.hull_version > since) for e in changed],
        "rm": [int(i) for i in removed],
    }
    return _frame(KIND_GK, payload, compress)


def _need(d: dict, key: str, typ, name: str):
    if key not in d:
        raise ValueError(f"data: {name} is missing {key!r}")
    v = d[key]
    if typ is float and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if not isinstance(v, typ) or isinstance(v, bool):
        raise ValueError(f"data: {name}.{key} has the wrong type ({type(v).__name__})")
    return v


def _dec_hull(h: Any, name: str) -> list:
    if not isinstance(h, dict):
        raise ValueError(f"data: {name}.h must be a map")
    o = _need(h, "o", bytes, name + ".h")
    q = _need(h, "q", float, name + ".h")
    n = _need(h, "n", list, name + ".h")
    d = _need(h, "d", bytes, name + ".h")
    if len(o) != 24 or not (q > 0 and np.isfinite(q)):
        raise ValueError(f"data: {name}.h has a bad anchor or step")
    anchor = np.frombuffer(o, "<f8")
    counts = []
    for rs in n:
        if not isinstance(rs, list) or not rs or not all(isinstance(c, int) and not isinstance(c, bool) and c >= 3 for c in rs):
            raise ValueError(f"data: {name}.h.n must list rings of >= 3 points")
        counts.append(rs)
    total = sum(sum(rs) for rs in counts)
    if len(d) != total * 6:
        raise ValueError(f"data: {name}.h.d holds {len(d)} bytes, expected {total * 6}")
    pts = np.frombuffer(d, "<i2").reshape(-1, 3).astype(np.float64) * q + anchor
    hull, k = [], 0
    for rs in counts:
        rings = []
        for c in rs:
            rings.append(torch.from_numpy(pts[k:k + c].copy()))
            k += c
        hull.append(Polygon3D(rings[0], rings[1:]))
    return hull


def _dec_entry(d: Any, name: str, has_hull_required: bool) -> tuple[MapEntry, bool]:
    if not isinstance(d, dict):
        raise ValueError(f"data: {name} must be a map")
    eid = _need(d, "i", int, name)
    c = _need(d, "c", int, name)
    k = _need(d, "k", int, name)
    p = _need(d, "p", bytes, name)
    if eid < 0:
        raise ValueError(f"data: {name}.i must be >= 0")
    try:
        cls = SurfaceClass(c)
    except ValueError:
        raise ValueError(f"data: {name}.c is not a surface class ({c})") from None
    if k not in (0, 1):
        raise ValueError(f"data: {name}.k must be 0 (plane) or 1 (cylinder)")
    keys = _PLANE if k == 0 else _CYL
    nf = sum(_SIZES[x] for x in keys)
    if len(p) != nf * 8:
        raise ValueError(f"data: {name}.p holds {len(p)} bytes, expected {nf * 8}")
    vals = torch.from_numpy(np.frombuffer(p, "<f8").copy())
    params, j = {}, 0
    for key in keys:
        s = _SIZES[key]
        params[key] = vals[j:j + s].reshape(()) if s == 1 else vals[j:j + s].clone()
        j += s
    t = _need(d, "t", list, name)
    if len(t) != 2 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in t):
        raise ValueError(f"data: {name}.t must be [first_seen, last_seen]")
    col = None
    if "col" in d:
        cb = d["col"]
        if not isinstance(cb, bytes) or len(cb) != 3:
            raise ValueError(f"data: {name}.col must be 3 bytes")
        col = torch.tensor(list(cb), dtype=_F64) / 255.0
    has_hull = "h" in d
    if has_hull_required and not has_hull:
        raise ValueError(f"data: {name} has no hull")
    hull = _dec_hull(d["h"], name) if has_hull else [Polygon3D(torch.zeros(3, 3, dtype=_F64))]
    e = MapEntry(id=eid, cls=cls, params=params, hull=hull, color=col, weight=_need(d, "w", float, name),
                 n_fusions=_need(d, "f", int, name), area=_need(d, "a", float, name),
                 first_seen=float(t[0]), last_seen=float(t[1]))
    try:
        _validate_entry(e, f"data: {name}")
    except (TypeError, ValueError) as ex:
        raise ValueError(str(ex)) from None
    return e, has_hull


def _apply_gk(m: GeometricMap, pl: dict, strict: bool) -> dict:
    frm = _need(pl, "from", int, "payload")
    to = _need(pl, "to", int, "payload")
    add = _need(pl, "add", list, "payload")
    chg = _need(pl, "chg", list, "payload")
    rm = _need(pl, "rm", list, "payload")
    if strict and frm > m.remote_version:
        raise ValueError(f"data: the update starts at version {frm} but this map has applied only up to {m.remote_version}; request changes since {m.remote_version}")
    if to < frm:
        raise ValueError("data: 'to' version precedes 'from'")
    if not all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in rm):
        raise ValueError("data: payload.rm must list ids >= 0")
    new = [_dec_entry(x, f"add[{i}]", True) for i, x in enumerate(add)]
    new += [_dec_entry(x, f"chg[{i}]", False) for i, x in enumerate(chg)]
    for e, has_hull in new:
        if not has_hull and e.id not in m:
            raise ValueError(f"data: changed entry {e.id} has no hull and is not in this map; request a full update")
    # everything decoded and checked: apply
    m.version += 1
    for i in rm:
        if i in m:
            m._drop(i)
    for e, has_hull in new:
        m._put(e, hull_changed=has_hull)
    m.remote_version = max(m.remote_version, to)
    return {"kind": "gk", "from": frm, "to": to, "added": len(add), "changed": len(chg), "removed": len(rm)}


# ============================================================================ point map
def _enc_keys(k: torch.Tensor) -> bytes:
    a = np.sort(k.cpu().numpy().astype(np.int64))
    diff = np.diff(a, prepend=np.int64(0)).astype("<i8")
    return zlib.compress(diff.tobytes(), 6)


def _dec_keys(b: bytes, n: int, name: str) -> torch.Tensor:
    try:
        d = zlib.decompressobj()
        raw = d.decompress(b, 8 * n + 1)
    except zlib.error as ex:
        raise ValueError(f"data: {name} cannot be decompressed ({ex})") from None
    if len(raw) != 8 * n or d.unconsumed_tail:
        raise ValueError(f"data: {name} holds {len(raw)} bytes, expected {8 * n}")
    return torch.from_numpy(np.cumsum(np.frombuffer(raw, "<i8")).astype(np.int64))


def encode_point_delta(pm: PointMap, since: int = 0, colors: bool = True) -> bytes:
    """Encode the voxels added and removed since version ``since`` (sorted keys, delta-coded,
    zlib), with uint8 colours of the added voxels when the map has colour."""
    if not isinstance(pm, PointMap):
        raise TypeError(f"pm must be a PointMap, got {type(pm).__name__}")
    added, removed = pm.delta_since(since)
    payload = {"from": int(since), "to": int(pm.version), "voxel": float(pm.voxel),
               "na": int(added.numel()), "a": _enc_keys(added), "nr": int(removed.numel()), "r": _enc_keys(removed)}
    if colors:
        col = pm.colors_of(added)
        if col is not None:
            payload["c"] = zlib.compress(np.clip(np.round(col.double().cpu().numpy() * 255), 0, 255).astype(np.uint8).tobytes(), 6)
    return _frame(KIND_PK, payload, compress=False)


def _apply_pk(pm: PointMap, pl: dict, strict: bool) -> dict:
    frm = _need(pl, "from", int, "payload")
    to = _need(pl, "to", int, "payload")
    vox = _need(pl, "voxel", float, "payload")
    na = _need(pl, "na", int, "payload")
    nr = _need(pl, "nr", int, "payload")
    if na < 0 or nr < 0 or na > (1 << 28) or nr > (1 << 28):
        raise ValueError("data: bad voxel counts")
    if abs(vox - pm.voxel) > 1e-9 * max(1.0, pm.voxel):
        raise ValueError(f"data: voxel size {vox} differs from this map's {pm.voxel}")
    if strict and frm > pm.remote_version:
        raise ValueError(f"data: the update starts at version {frm} but this map has applied only up to {pm.remote_version}")
    added = _dec_keys(_need(pl, "a", bytes, "payload"), na, "payload.a")
    removed = _dec_keys(_need(pl, "r", bytes, "payload"), nr, "payload.r")
    col = None
    if "c" in pl:
        cb = _need(pl, "c", bytes, "payload")
        try:
            raw = zlib.decompress(cb)
        except zlib.error as ex:
            raise ValueError(f"data: payload.c cannot be decompressed ({ex})") from None
        if len(raw) != 3 * na:
            raise ValueError("data: payload.c has the wrong size")
        col = torch.from_numpy(np.frombuffer(raw, np.uint8).reshape(-1, 3).astype(np.float64) / 255.0)
    pm.apply_delta(added, removed, col)
    pm.remote_version = max(pm.remote_version, to)
    return {"kind": "pk", "from": frm, "to": to, "added": na, "removed": nr}


# ============================================================================ entry point
def apply_changes(target: GeometricMap | PointMap, data: bytes, strict: bool = True) -> dict:
    """Apply a message from :func:`encode_changes` (to a :class:`GeometricMap`) or
    :func:`encode_point_delta` (to a :class:`PointMap`) on the receiving side.

    With ``strict`` (default) an update whose ``from`` version is newer than the last version
    applied from that sender (``target.remote_version``) is a gap and is refused. Pass
    ``strict=False`` on a return channel where the sender's versions start from a state the
    receiver already holds (operator edits made on top of a map received from the robot).

    Returns a small summary dict. Raises ``ValueError`` (map unchanged) for corrupt, truncated
    or out-of-order messages and for a message of the other kind.
    """
    kind, pl = decode_message(data)
    if isinstance(target, GeometricMap):
        if kind != KIND_GK:
            raise ValueError("data: a point-map delta cannot be applied to a GeometricMap")
        return _apply_gk(target, pl, strict)
    if isinstance(target, PointMap):
        if kind != KIND_PK:
            raise ValueError("data: geometric-map changes cannot be applied to a PointMap")
        return _apply_pk(target, pl, strict)
    raise TypeError(f"target must be a GeometricMap or PointMap, got {type(target).__name__}")
