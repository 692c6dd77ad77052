"""Skeleton readers: the project's JSON format, SWC, SynthAorta .bin, VMTK centreline .vtp.

JSON format (vesselhex skeleton, version 1)::

    {"format": "vesselhex-skeleton", "version": 1, "units": "mm",
     "points": [[x, y, z], ...], "radii": [r, ...], "edges": [[i, j], ...],
     "names": {"<point id>": "inlet", ...}}      # names optional; ids 0-based
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from vesselhex.errors import InputError
from vesselhex.io.atomic import atomic_open
from vesselhex.skeleton.graph import Skeleton
from vesselhex.skeleton.validate import validate

SKELETON_SUFFIXES = (".json", ".swc", ".bin")


def read_skeleton(path: str | Path) -> Skeleton:
    """Read and validate a skeleton; the format is chosen from the file name."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if path.is_dir():
        raise InputError(f"{path}: is a folder, expected a skeleton file")
    suffix = path.suffix.lower()
    if suffix == ".json":
        sk = _read_json(path)
    elif suffix == ".swc":
        sk = _read_swc(path)
    elif suffix == ".bin":
        sk = _read_synthaorta(path)
    elif suffix == ".vtp":
        sk = _read_vmtk_vtp(path)
    else:
        raise InputError(f"{path}: unknown skeleton format '{suffix}' (use .json, .swc, SynthAorta .bin, .vtp)")
    return validate(sk, source=str(path))


def write_skeleton_json(path: str | Path, sk: Skeleton, units: str | None = None) -> None:
    data = {"format": "vesselhex-skeleton", "version": 1,
            "points": np.asarray(sk.points).tolist(), "radii": np.asarray(sk.radii).tolist(),
            "edges": np.asarray(sk.edges).tolist(),
            "names": {str(k): v for k, v in sk.names.items()}}
    if units:
        data["units"] = units
    with atomic_open(path, "w") as fh:
        json.dump(data, fh)


def _read_json(path: Path) -> Skeleton:
    try:
        data = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not valid JSON ({exc.__class__.__name__}: {str(exc)[:80]})") from None
    if not isinstance(data, dict) or not all(k in data for k in ("points", "radii", "edges")):
        raise InputError(f"{path}: JSON skeleton needs 'points', 'radii' and 'edges'")
    try:
        pts = np.asarray(data["points"], dtype=np.float64)
        rad = np.asarray(data["radii"], dtype=np.float64)
        edges = np.asarray(data["edges"], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{path}: 'points', 'radii' and 'edges' must be numeric arrays") from None
    if edges.ndim == 2 and edges.shape[1] == 2 and np.all(np.isfinite(edges)) and np.all(edges == np.round(edges)):
        edges = edges.astype(np.int64)
    names = {}
    for k, v in (data.get("names") or {}).items():
        try:
            names[int(k)] = str(v)
        except ValueError:
            raise InputError(f"{path}: names keys must be point ids, got {k!r}") from None
    return Skeleton(points=pts, radii=rad, edges=edges, names=names)


def _read_swc(path: Path) -> Skeleton:
    """SWC: 'id type x y z radius parent' per line, '#' comments, parent -1 for roots."""
    rows = []
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text SWC file") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) < 7:
            raise InputError(f"{path}:{lineno}: SWC lines need 7 columns (id type x y z radius parent)")
        try:
            rows.append([float(v) for v in parts[:7]])
        except ValueError:
            raise InputError(f"{path}:{lineno}: non-numeric SWC value") from None
    if not rows:
        raise InputError(f"{path}: empty SWC file")
    a = np.asarray(rows)
    ids = a[:, 0].astype(np.int64)
    if len(np.unique(ids)) != len(ids):
        raise InputError(f"{path}: duplicate SWC point ids")
    index = {int(i): k for k, i in enumerate(ids)}
    edges = []
    for k, parent in enumerate(a[:, 6].astype(np.int64)):
        if parent < 0:
            continue
        if int(parent) not in index:
            raise InputError(f"{path}: point {int(ids[k])} has unknown parent id {int(parent)}")
        edges.append((index[int(parent)], k))
    return Skeleton(points=a[:, 2:5], radii=a[:, 5], edges=np.asarray(edges, dtype=np.int64).reshape(-1, 2))


def _read_synthaorta(path: Path) -> Skeleton:
    """SynthAorta case: SkeletonNodes_<i>.bin (float32 xyz); SkeletonRadii_<i>.bin and
    Skeleton_ConnMat.bin (uint32 pairs, 1-based) found beside it by name."""
    m = re.fullmatch(r"Skeleton(?:Nodes|Radii)_(\d+)\.bin", path.name)
    if not m:
        raise InputError(f"{path}: expected a SynthAorta SkeletonNodes_<i>.bin file")
    i = m.group(1)
    nodes_p = path.with_name(f"SkeletonNodes_{i}.bin")
    radii_p = path.with_name(f"SkeletonRadii_{i}.bin")
    conn_p = path.with_name("Skeleton_ConnMat.bin")
    for p in (nodes_p, radii_p, conn_p):
        if not p.exists():
            raise InputError(f"{path}: SynthAorta case needs {p.name} beside it")

    nodes = np.fromfile(nodes_p, dtype="<f4")
    radii = np.fromfile(radii_p, dtype="<f4")
    conn = np.fromfile(conn_p, dtype="<u4")
    if nodes.size == 0 or nodes.size % 3:
        raise InputError(f"{nodes_p}: size {nodes_p.stat().st_size} bytes is not a float32 xyz array")
    if radii.size != nodes.size // 3:
        raise InputError(f"{radii_p}: {radii.size} radii for {nodes.size // 3} points")
    if conn.size == 0 or conn.size % 2:
        raise InputError(f"{conn_p}: not a uint32 array of point pairs")
    edges = conn.reshape(-1, 2).astype(np.int64) - 1
    return Skeleton(points=nodes.reshape(-1, 3).astype(np.float64), radii=radii.astype(np.float64), edges=edges)


def _read_vmtk_vtp(path: Path) -> Skeleton:
    """VMTK centreline: polylines with a MaximumInscribedSphereRadius point array (read with VTK)."""
    try:
        from vtkmodules.util.numpy_support import vtk_to_numpy
        from vtkmodules.vtkIOXML import vtkXMLPolyDataReader
    except ImportError:  # pragma: no cover - vtk is a dependency of the viz extra
        raise InputError(f"{path}: reading .vtp centrelines needs VTK (pip install vesselhex[viz])") from None
    reader = vtkXMLPolyDataReader()
    if not reader.CanReadFile(str(path)):
        raise InputError(f"{path}: not a readable VTK XML polydata (.vtp) file")
    reader.SetFileName(str(path))
    reader.Update()
    poly = reader.GetOutput()
    if poly is None or poly.GetNumberOfPoints() == 0:
        raise InputError(f"{path}: contains no points")
    pd = poly.GetPointData()
    names = [pd.GetArrayName(i) for i in range(pd.GetNumberOfArrays())]
    rname = next((k for k in names if k and k.lower().startswith("maximuminscribedsphereradius")), None)
    if rname is None:
        raise InputError(f"{path}: no MaximumInscribedSphereRadius point array (not a VMTK centreline?)")
    lines = poly.GetLines()
    if lines is None or lines.GetNumberOfCells() == 0:
        raise InputError(f"{path}: contains no polylines")
    offsets = vtk_to_numpy(lines.GetOffsetsArray()).astype(np.int64)
    conn = vtk_to_numpy(lines.GetConnectivityArray()).astype(np.int64)
    edges = []
    for a, b in zip(offsets[:-1], offsets[1:]):
        ids = conn[a:b]
        if len(ids) > 1:
            edges.append(np.stack([ids[:-1], ids[1:]], axis=1))
    if not edges:
        raise InputError(f"{path}: polylines have no segments")
    pts = vtk_to_numpy(poly.GetPoints().GetData()).astype(np.float64)
    rad = vtk_to_numpy(pd.GetArray(rname)).astype(np.float64).reshape(-1)
    return merge_coincident(pts, rad, np.concatenate(edges))


def merge_coincident(points: np.ndarray, radii: np.ndarray, edges: np.ndarray, rel_tol: float = 1e-9) -> Skeleton:
    """Merge coincident points (VMTK centrelines repeat the shared parts of branches)."""
    scale = max(float(np.ptp(points, axis=0).max()), 1e-300)
    key = np.round(points / (rel_tol * scale * 1e3)).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    e = inverse[edges]
    e = e[e[:, 0] != e[:, 1]]
    e = np.unique(np.sort(e, axis=1), axis=0)
    return Skeleton(points=points[first], radii=radii[first], edges=e)
