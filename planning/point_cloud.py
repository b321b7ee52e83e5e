"""Reading a point-cloud file (.ply, .pcd, .xyz, .xyzn, .pts) for registration.

    points, normals = read_point_cloud(Path("scan.ply"))   # (N, 3) metres, normals (N, 3) or None

Headers are checked against the file's size before Open3D allocates what they claim; every problem is a
:class:`~auscultate.planning.reg_common.RegistrationInputError` naming the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from auscultate.planning.reg_common import RegistrationInputError

#: a point-cloud header longer than this is not one (real PLY/PCD headers are a few hundred bytes)
_HEADER_MAX = 64 * 1024
_PLY_SIZES = {
    "char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
    "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8,
}  # fmt: skip


def _check_ply_header(name: str, head: bytes, size: int) -> None:
    """Check a PLY header against the file's size before Open3D allocates what it claims: a header that
    promises more vertices than the file can hold (10^9 vertices in 1.3 KB) is refused, not allocated.

    The smallest body that holds the declared elements: binary, every fixed property's bytes plus each list's
    count field; ASCII, one character and one separator per value."""
    end = head.find(b"end_header")
    if end < 0:
        raise RegistrationInputError(f"{name}: no 'end_header' in the first {_HEADER_MAX // 1024} KiB; not a PLY file")
    nl = head.find(b"\n", end)
    body = size - (nl + 1 if nl >= 0 else len(head))
    fmt = ""
    elements: list[tuple[str, int, list[int]]] = []  # name, count, per-property minimal byte sizes
    for raw in head[:end].decode("ascii", errors="replace").splitlines()[1:]:
        tok = raw.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        bad = RegistrationInputError(f"{name}: malformed PLY header line {raw.strip()!r}")
        if tok[0] == "format" and len(tok) >= 2:
            fmt = tok[1]
        elif tok[0] == "element" and len(tok) == 3:
            try:
                count = int(tok[2])
            except ValueError:
                raise bad from None
            if count < 0:
                raise bad
            elements.append((tok[1], count, []))
        elif tok[0] == "property" and elements:
            if len(tok) == 5 and tok[1] == "list" and tok[2] in _PLY_SIZES and tok[3] in _PLY_SIZES:
                elements[-1][2].append(_PLY_SIZES[tok[2]])  # a list holds at least its count
            elif len(tok) == 3 and tok[1] in _PLY_SIZES:
                elements[-1][2].append(_PLY_SIZES[tok[1]])
            else:
                raise bad
        else:
            raise bad
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise RegistrationInputError(f"{name}: unknown PLY format {fmt!r}")
    if fmt == "ascii":
        need = sum(max(0, 2 * count * len(props) - 1) for _, count, props in elements)
    else:
        need = sum(count * sum(props) for _, count, props in elements)
    if need > body:
        claim = ", ".join(f"{count} {el}" for el, count, _ in elements)
        raise RegistrationInputError(
            f"{name}: the header declares {claim}, which needs at least {need} bytes, but the file holds "
            f"{max(body, 0)} after its header; the file is cut short or its header is wrong"
        )


def _check_pcd_header(name: str, head: bytes, size: int) -> None:
    """The same check for a PCD header (``POINTS`` times the row size against the data that follows)."""
    fields: dict[str, list[str]] = {}
    pos = 0
    for line in head.split(b"\n"):
        pos += len(line) + 1
        tok = line.decode("ascii", errors="replace").split()
        if not tok or tok[0].startswith("#"):
            continue
        fields[tok[0].upper()] = tok[1:]
        if tok[0].upper() == "DATA":
            break
    else:
        raise RegistrationInputError(f"{name}: no DATA line in the first {_HEADER_MAX // 1024} KiB; not a PCD file")
    try:
        sizes = [int(v) for v in fields.get("SIZE", [])]
        counts = [int(v) for v in fields.get("COUNT", ["1"] * len(sizes))]
        points = int(fields["POINTS"][0]) if "POINTS" in fields else int(fields["WIDTH"][0]) * int(fields["HEIGHT"][0])
    except (ValueError, KeyError, IndexError):
        raise RegistrationInputError(f"{name}: malformed PCD header (SIZE, COUNT, POINTS)") from None
    if points < 0 or len(counts) != len(sizes) or any(v <= 0 for v in sizes + counts):
        raise RegistrationInputError(f"{name}: malformed PCD header (SIZE, COUNT, POINTS)")
    data = (fields.get("DATA") or [""])[0].lower()
    body = size - pos
    if data == "ascii":
        need = max(0, 2 * points * sum(counts) - 1)
    elif data == "binary":
        need = points * sum(s * c for s, c in zip(sizes, counts, strict=True))
    else:  # binary_compressed: LZF output; allow any plausible ratio but not 10^9 points in a few KiB
        need = points * sum(s * c for s, c in zip(sizes, counts, strict=True)) // 1000
    if need > body:
        raise RegistrationInputError(
            f"{name}: the header declares {points} points, which need at least {need} bytes, but the file holds "
            f"{max(body, 0)} after its header; the file is cut short or its header is wrong"
        )


def read_point_cloud(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a .ply / .pcd / .xyz / .xyzn / .pts point cloud with Open3D: (points (N,3), normals or None)."""
    import open3d as o3d

    path = Path(path)
    if path.is_dir():
        raise RegistrationInputError(f"{path} is a folder; give a .ply/.pcd/.xyz point cloud file")
    if not path.is_file():
        raise RegistrationInputError(f"{path} does not exist; give a .ply/.pcd/.xyz point cloud file")
    if path.suffix.lower() not in (".ply", ".pcd", ".xyz", ".xyzn", ".xyzrgb", ".pts"):
        raise RegistrationInputError(f"{path.name}: unsupported extension; use .ply, .pcd or .xyz")
    with open(path, "rb") as fh:
        head = fh.read(_HEADER_MAX)
    if path.suffix.lower() == ".ply" and not head.startswith(b"ply"):
        raise RegistrationInputError(f"{path.name} is not a PLY file (no 'ply' header)")
    if path.suffix.lower() == ".ply":
        _check_ply_header(path.name, head, path.stat().st_size)
    elif path.suffix.lower() == ".pcd":
        _check_pcd_header(path.name, head, path.stat().st_size)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pcd = o3d.io.read_point_cloud(path)
    pts = np.asarray(pcd.points, dtype=np.float64)
    if len(pts) == 0:
        raise RegistrationInputError(f"{path.name} holds no points (empty or not a point cloud)")
    normals = np.asarray(pcd.normals, dtype=np.float64) if pcd.has_normals() else None
    return pts, normals
