"""Stability of configurations: margins against HiGHS, the conic/ideal relation, chunking."""

import numpy as np
import pytest

from jaxforce.contacts import ContactSet
from jaxforce.objects import Object, gravity_wrench, rotation_matrix
from jaxforce.operations import circular_cut, operation_wrenches
from jaxforce.stability import configuration_margins, gravity_margins
from reference import reference_safety_factor

REL_TOL = 1e-6
EDGES = 8


def edge_pinches(board, n_configs, rng, n_grippers=2):
    """Random top/bottom pinches near the board's long edges, one pair per gripper."""
    hx, hy, hz = board.mesh.extents / 2
    points, normals = [], []
    for _ in range(n_grippers):
        x = rng.uniform(-hx + 0.02, hx - 0.02, n_configs)
        y = rng.choice([-1.0, 1.0], n_configs) * (hy - rng.uniform(0.005, 0.03, n_configs))
        points += [
            np.stack([x, y, np.full(n_configs, hz)], 1),
            np.stack([x, y, np.full(n_configs, -hz)], 1),
        ]
        normals += [np.tile([0, 0, -1.0], (n_configs, 1)), np.tile([0, 0, 1.0], (n_configs, 1))]
    return ContactSet.create(
        np.stack(points, 1),
        np.stack(normals, 1),
        mu=0.5,
        fmax=rng.uniform(15, 70, (n_configs, 1)),
        torsion=0.0033,
    )


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    board = Object.board()
    contacts = edge_pinches(board, 12, rng)
    ops = circular_cut([0.0, 0.0, 0.01], 0.08, n_forces=6)
    R = rotation_matrix([1.0, 0.3, 0.0], 0.4)
    return board, contacts, ops, R


def reference_margins(board, contacts, ops, R, model):
    w_g = gravity_wrench(board.mass, R)
    w_ops = operation_wrenches(ops, board.com, model=model)
    margin = np.empty((len(ops), contacts.n_configs))
    for c in range(contacts.n_configs):
        args = (contacts.points[c] - board.com, contacts.normals[c])
        kw = dict(
            mu=contacts.mu[c],
            fmax=contacts.fmax[c],
            edges=EDGES,
            torsion=contacts.torsion[c],
            s_max=10.0,
        )
        s_g = reference_safety_factor(*args, w_g, **kw)
        for i in range(len(ops)):
            margin[i, c] = min(
                [s_g] + [reference_safety_factor(*args, w_g + w, **kw) for w in w_ops[i]]
            )
    return margin


@pytest.mark.parametrize("model", ["ideal", "conic"])
def test_margins_match_highs(scene, model):
    board, contacts, ops, R = scene
    result = configuration_margins(contacts, ops, board, R, model=model, edges=EDGES, screen=False)
    expected = reference_margins(board, contacts, ops, R, model)
    assert result.margin.shape == (len(ops), contacts.n_configs)
    assert np.all(np.abs(result.margin - expected) <= REL_TOL * np.maximum(expected, 1e-3))
    assert np.array_equal(result.stable, result.margin >= 1.0)
    assert 0 < result.stable.sum() < result.stable.size  # the scene tests both outcomes


@pytest.mark.parametrize("model", ["ideal", "conic"])
def test_screened_margins_decide_like_highs(scene, model):
    """Screening skips loads once one fails: the same decisions, exact margins where stable, and
    below 1 an upper bound of HiGHS's margin that is itself below 1."""
    board, contacts, ops, R = scene
    result = configuration_margins(contacts, ops, board, R, model=model, edges=EDGES, screen=True)
    expected = reference_margins(board, contacts, ops, R, model)
    assert np.array_equal(result.stable, expected >= 1.0)
    stable = result.stable
    assert np.all(np.abs(result.margin - expected)[stable] <= REL_TOL * expected[stable])
    assert np.all(result.margin[~stable] >= expected[~stable] - REL_TOL)
    assert np.all(result.margin[~stable] < 1.0)
    assert np.any(result.margin[~stable] > expected[~stable] + 1e-3)  # some loads were skipped


def test_dual_certificates_skip_lps_and_change_no_decision(scene, monkeypatch):
    """The screen's dual bounds settle failing loads without an LP: fewer LPs than screening by
    solving alone, the same stable mask and the same margins >= 1 as solving every load."""
    from jaxforce import stability

    board, contacts, ops, R = scene
    full = configuration_margins(contacts, ops, board, R, model="conic", edges=EDGES, screen=False)
    solved = []
    real = stability.certify.certified_safety_factor

    def counting(points, normals, wrench, **kw):
        solved.append(np.broadcast_shapes(np.shape(points)[:-2], np.shape(wrench)[:-1]))
        return real(points, normals, wrench, **kw)

    monkeypatch.setattr(stability.certify, "certified_safety_factor", counting)
    monkeypatch.setattr(stability, "CERTAIN_FAILURE", -np.inf)  # no bound certifies anything
    without = configuration_margins(contacts, ops, board, R, model="conic", edges=EDGES)
    n_without = sum(int(np.prod(s)) for s in solved)
    monkeypatch.setattr(stability, "CERTAIN_FAILURE", 1.0 - 1e-9)
    solved.clear()
    screened = configuration_margins(contacts, ops, board, R, model="conic", edges=EDGES)
    n_with = sum(int(np.prod(s)) for s in solved)
    assert n_with < n_without
    for result in (without, screened):
        assert np.array_equal(result.stable, full.stable)
        np.testing.assert_array_equal(result.margin[full.stable], full.margin[full.stable])
        assert np.all(result.margin[~full.stable] >= full.margin[~full.stable] - 1e-9)
        assert np.all(result.margin[~full.stable] < 1.0)


def test_conic_stable_implies_ideal_stable_and_chunking_is_invisible(scene):
    board, contacts, ops, R = scene
    ideal = configuration_margins(contacts, ops, board, R, model="ideal")
    conic = configuration_margins(contacts, ops, board, R, model="conic")
    assert np.all(conic.margin <= ideal.margin + 1e-9)
    assert not np.any(conic.stable & ~ideal.stable)
    # Chunks of 7 LPs (one configuration each, padded) give the same answer as one big chunk, up to
    # the last bits that a different vector width may round differently.
    chunked = configuration_margins(contacts, ops, board, R, model="conic", chunk_lps=7)
    assert np.allclose(chunked.margin, conic.margin, rtol=1e-10, atol=0)


def test_outer_pyramid_brackets_inner(scene):
    board, contacts, ops, R = scene
    inner = configuration_margins(contacts, ops, board, R, pyramid="inner", screen=False)
    outer = configuration_margins(contacts, ops, board, R, pyramid="outer", screen=False)
    assert np.all(outer.margin >= inner.margin - 1e-9)


def test_gravity_margins_per_pose(scene):
    board, contacts, _, _ = scene
    rotations = np.stack([np.eye(3), rotation_matrix([1, 0, 0], np.pi / 2)])
    s = gravity_margins(contacts, board, rotations)
    assert s.shape == (2, contacts.n_configs)
    for p, R in enumerate(rotations):
        for c in (0, 5):
            ref = reference_safety_factor(
                contacts.points[c] - board.com,
                contacts.normals[c],
                gravity_wrench(board.mass, R),
                mu=contacts.mu[c],
                fmax=contacts.fmax[c],
                edges=EDGES,
                torsion=contacts.torsion[c],
                s_max=10.0,
            )
            assert abs(s[p, c] - ref) <= REL_TOL * max(ref, 1e-3)


def test_rejects_bad_rotation(scene):
    board, contacts, ops, _ = scene
    with pytest.raises(ValueError, match="rotation_world_object"):
        configuration_margins(contacts, ops, board, np.ones((3, 3)))
    with pytest.raises(ValueError, match="pyramid"):
        configuration_margins(contacts, ops, board, np.eye(3), pyramid="exact")
