"""Dissected aortas meshed lumen by lumen: validity per gmsh, quality, volume, wall fit, groups.

Oracles: gmsh (minDetJac, Gauss volume, physical groups of the written .msh), the signed volume
of the input triangle surfaces, libigl point-to-triangle distances.
"""
from __future__ import annotations

import functools

import igl
import numpy as np
import pytest

from vesselhex.dissection import LUMINA, cap_faces, merge_meshes, mesh_dissection, mesh_dissection_lumina
from vesselhex.io.msh import write_msh
from vesselhex.quality import scaled_jacobian
from vesselhex.synth import DissectionParams, generate_dissection

P, N_EL = 2, 1
# (seed, aspect range, span range): aspect ratios 1..4, crescents up to 270 degrees
CASES = {
    "s0": (0, (1.05, 4.0), (120.0, 270.0)),
    "s1": (1, (1.0, 2.0), (200.0, 270.0)),
    "s2": (2, (2.0, 4.0), (120.0, 200.0)),
}




@functools.lru_cache(maxsize=None)
def case(key: str):
    seed, aspect, span = CASES[key]
    d = generate_dissection(DissectionParams(seed=seed, aspect_range=aspect, span_range=span,
                                             n_stations=60, n_around=64))
    return d, mesh_dissection_lumina(d, order=P, n_el=N_EL, return_sections=True)


def _signed_volume(V, F):
    return float(np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6.0)


def _gmsh_open(api, path):
    api.clear()
    api.open(str(path))
    types, _, _ = api.model.mesh.getElements(3)
    assert len(types) == 1
    t = int(types[0])
    tags = np.asarray(api.model.mesh.getElementsByType(t)[0], dtype=np.int64)
    return t, tags


@pytest.mark.parametrize("key", sorted(CASES))
def test_lumina_valid_quality_volume(key, gmsh_api, tmp_path):
    d, parts = case(key)
    for name in LUMINA:
        blocks, mesh, sec = parts[name]
        path = tmp_path / f"{name}.msh"
        write_msh(path, mesh)
        t, tags = _gmsh_open(gmsh_api, path)
        assert tags.size == mesh.n_cells
        q = np.asarray(gmsh_api.model.mesh.getElementQualities(tags, "minDetJac"))
        assert np.all(q > 0), f"{key} {name}: {(q <= 0).sum()} elements invalid per gmsh"
        sj = scaled_jacobian(mesh)
        print(f"{key} {name}: m={sec.m} blocks={blocks.n_blocks} aspect<={sec.aspect.max():.2f} "
              f"convexity>={sec.convexity.min():.2f} SJ min {sj.min():.3f} median {np.median(sj):.3f}")
        assert sj.min() >= 0.1, f"{key} {name}: scaled Jacobian min {sj.min():.3f}"
        assert np.median(sj) >= 0.8, f"{key} {name}: scaled Jacobian median {np.median(sj):.3f}"
        # volume by gmsh's Gauss rule vs the triangle surface's signed volume
        lc, w = gmsh_api.model.mesh.getIntegrationPoints(t, f"Gauss{3 * P}")
        det = np.asarray(gmsh_api.model.mesh.getJacobians(t, lc)[1]).reshape(tags.size, -1)
        vol = float(np.sum(det @ np.asarray(w)))
        ref = _signed_volume(*getattr(d, name))
        print(f"   volume {vol:.1f} vs surface {ref:.1f} ({100 * (vol / ref - 1):+.2f} %)")
        assert abs(vol / ref - 1.0) < 0.03


def _wall_triangles(mesh):
    """Linear triangles through the nodes of the wall quads (tensor order, (p+1)^2 nodes)."""
    p = mesh.order
    wall = mesh.bfaces[mesh.bface_tag == 1].reshape(-1, p + 1, p + 1)  # [f, b, a]
    a, b = np.meshgrid(np.arange(p), np.arange(p), indexing="xy")
    a, b = a.ravel(), b.ravel()
    v00, v10 = wall[:, b, a], wall[:, b, a + 1]
    v01, v11 = wall[:, b + 1, a], wall[:, b + 1, a + 1]
    T = np.concatenate([np.stack([v00, v10, v11], -1), np.stack([v00, v11, v01], -1)], axis=1)
    return T.reshape(-1, 3)


@pytest.mark.parametrize("key", sorted(CASES))
def test_surface_within_tenth_of_minor_axis(key):
    d, parts = case(key)
    rng = np.random.default_rng(0)
    for name in LUMINA:
        blocks, mesh, sec = parts[name]
        V, F = getattr(d, name)
        F = np.asarray(F, dtype=np.int64)
        wall = np.setdiff1d(np.arange(len(F)), cap_faces(V, F, d.caps[name]))
        f = rng.choice(wall, 4000)
        r = rng.random((f.size, 2))
        r = np.where(r.sum(1, keepdims=True) > 1, 1 - r, r)
        X = V[F[f, 0]] + r[:, :1] * (V[F[f, 1]] - V[F[f, 0]]) + r[:, 1:] * (V[F[f, 2]] - V[F[f, 0]])
        T = _wall_triangles(mesh)
        d2, _, _ = igl.point_mesh_squared_distance(X, mesh.points, T.astype(np.int64))
        # local minor semi-axis: that of the nearest section (by distance to the section origin)
        k = np.argmin(np.linalg.norm(X[:, None, :] - sec.origin[None, :, :], axis=2), axis=1)
        rel = np.sqrt(d2) / sec.semi_axes[k, 1]
        rel_w = np.sqrt(d2) / sec.half_width[k]
        print(f"{key} {name}: surface-to-mesh distance / minor semi-axis max {rel.max():.4f} "
              f"(/ half-width max {rel_w.max():.4f})")
        assert rel.max() <= 0.10


def test_combined_msh_groups(gmsh_api, tmp_path):
    d, parts = case("s0")
    combined = merge_meshes([parts[n][1] for n in LUMINA], list(LUMINA))
    assert set(combined.region_names.values()) == set(LUMINA)
    path = tmp_path / "dissection.msh"
    write_msh(path, combined)
    _gmsh_open(gmsh_api, path)
    names = {(dim, gmsh_api.model.getPhysicalName(dim, tag)) for dim, tag in gmsh_api.model.getPhysicalGroups()}
    want = {(3, "true_lumen"), (3, "false_lumen")}
    for lum in LUMINA:
        want |= {(2, f"{lum}_wall"), (2, f"{lum}_inlet"), (2, f"{lum}_outlet")}
    assert want <= names, f"missing {want - names}"
    # each volume group holds exactly its lumen's elements
    for dim, tag in gmsh_api.model.getPhysicalGroups(3):
        nm = gmsh_api.model.getPhysicalName(dim, tag)
        n = sum(len(gmsh_api.model.mesh.getElements(3, e)[1][0])
                for e in gmsh_api.model.getEntitiesForPhysicalGroup(dim, tag))
        assert n == parts[nm][1].n_cells
    # the two lumina do not share nodes and sit apart (the flap)
    reg = combined.regions()
    a = np.unique(combined.cells[reg == 0])
    b = np.unique(combined.cells[reg == 1])
    assert np.intersect1d(a, b).size == 0


def test_mesh_dissection_matches_parts():
    d = generate_dissection(DissectionParams(seed=4, n_stations=24, n_around=48, descending_length=60.0))
    m = mesh_dissection(d, order=1, n_el=1)
    assert m.region_names == {0: "true_lumen", 1: "false_lumen"}
    tags = set(m.tag_names.values())
    assert {"true_lumen_wall", "true_lumen_inlet", "true_lumen_outlet", "false_lumen_wall",
            "false_lumen_inlet", "false_lumen_outlet"} == tags
    assert np.all(scaled_jacobian(m) > 0)
