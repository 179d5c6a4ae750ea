"""The regrasp DP against brute force over all sequences; baselines; feasibility tensor."""

import itertools

import numpy as np
import pytest

from jaxforce.planner import (
    InfeasibleTaskError,
    _dp,
    count_moves,
    executable_sequence,
    feasibility_tensor,
    greedy_sequence,
    min_regrasp_sequence,
    naive_sequence,
)

# Margins are drawn from a few integers so that ties (the tie-break rule) are common; min is
# exact, so the DP and brute force must agree exactly.
MARGIN_LEVELS = 4


def _random_problem(rng, shape, density=0.35):
    stable = rng.random(shape) < density
    for i in range(shape[0]):
        if not stable[i].any():
            stable[i].flat[rng.integers(stable[i].size)] = True
    margin = rng.integers(1, MARGIN_LEVELS + 1, size=shape).astype(np.float32)
    return stable, margin


def _full_state(cfg, poses, n_arms):
    cfg = [int(c) for c in cfg]
    p = cfg[0] if poses else 0
    arms = cfg[1:] if poses else cfg
    return (p, arms[0], arms[1] if n_arms == 2 else 0)


def _brute_force(stable, margin, initial, poses, forbidden=None):
    """Lexicographic best (moves, pose changes, -min margin) over every stable sequence."""
    n_ops = stable.shape[0]
    n_arms = stable.ndim - (2 if poses else 1)
    options = [np.argwhere(stable[i]) for i in range(n_ops)]
    best = None
    for seq in itertools.product(*options):
        cfg = np.array(seq)
        if forbidden:
            states = [_full_state(c, poses, n_arms) for c in cfg]
            if any((states[s - 1], states[s]) in edges for s, edges in forbidden.items()):
                continue
        moves, pose_changes = count_moves(cfg, initial, poses=poses)
        mm = min(float(margin[i][tuple(c)]) for i, c in enumerate(cfg))
        key = (moves, pose_changes, -mm)
        if best is None or key < best:
            best = key
    return best


def _check_sequence(result, stable, margin, initial, poses):
    cfg = result.configs
    assert cfg.shape == (stable.shape[0], stable.ndim - 1)
    for i, c in enumerate(cfg):
        assert stable[i][tuple(c)], f"operation {i}: configuration {c} is not stable"
    assert count_moves(cfg, initial, poses=poses) == (result.cost, result.pose_changes)
    if margin is not None:
        assert result.min_margin == min(float(margin[i][tuple(c)]) for i, c in enumerate(cfg))


CASES = [
    # (shape, poses)
    ((4, 5), False),  # one arm
    ((4, 3, 3), False),  # dual arm
    ((4, 2, 4), True),  # one arm, two poses
    ((4, 2, 3, 3), True),  # dual arm, two poses
    ((1, 3, 2), False),  # a single operation
]


@pytest.mark.parametrize("shape,poses", CASES)
@pytest.mark.parametrize("with_initial", [False, True])
def test_dp_matches_brute_force(shape, poses, with_initial):
    rng = np.random.default_rng(hash((shape, poses, with_initial)) % 2**32)
    for _ in range(25):
        stable, margin = _random_problem(rng, shape)
        initial = tuple(int(rng.integers(0, n)) for n in shape[1:]) if with_initial else None
        result = min_regrasp_sequence(stable, margin, initial, poses=poses)
        _check_sequence(result, stable, margin, initial, poses)
        best = _brute_force(stable, margin, initial, poses)
        assert (result.cost, result.pose_changes, -result.min_margin) == best


@pytest.mark.parametrize("shape,poses", [((4, 3, 3), False), ((4, 2, 2, 3), True)])
def test_dp_with_forbidden_edges_matches_brute_force(shape, poses):
    rng = np.random.default_rng(7)
    n_arms = len(shape) - (2 if poses else 1)
    for _ in range(12):
        stable, margin = _random_problem(rng, shape, density=0.5)
        first = min_regrasp_sequence(stable, margin, poses=poses)
        # Forbid the edges of the optimum (the planner's lazy re-planning does exactly this),
        # plus a few random ones.
        states = [_full_state(c, poses, n_arms) for c in first.configs]
        forbidden = {s: [(states[s - 1], states[s])] for s in range(1, shape[0])}
        for _ in range(3):
            s = int(rng.integers(1, shape[0]))
            src = _full_state(np.argwhere(stable[s - 1])[0], poses, n_arms)
            dst = _full_state(np.argwhere(stable[s])[-1], poses, n_arms)
            forbidden[s].append((src, dst))
        best = _brute_force(stable, margin, None, poses, forbidden)
        if best is None:
            with pytest.raises(InfeasibleTaskError, match="forbidden"):
                min_regrasp_sequence(stable, margin, poses=poses, forbidden=forbidden)
            continue
        result = min_regrasp_sequence(stable, margin, poses=poses, forbidden=forbidden)
        _check_sequence(result, stable, margin, None, poses)
        got = [_full_state(c, poses, n_arms) for c in result.configs]
        for s, edges in forbidden.items():
            assert (got[s - 1], got[s]) not in edges
        assert (result.cost, result.pose_changes, -result.min_margin) == best


def test_margin_tie_break_prefers_largest_bottleneck():
    # Two one-move sequences; the second has the larger smallest margin.
    stable = np.zeros((2, 3, 1), dtype=bool)
    margin = np.zeros((2, 3, 1), dtype=np.float32)
    stable[0, [0, 1], 0] = True
    stable[1, [2], 0] = True
    margin[0, 0, 0], margin[0, 1, 0], margin[1, 2, 0] = 1.5, 3.0, 2.0
    result = min_regrasp_sequence(stable, margin)
    assert result.cost == 1
    assert result.configs[:, 0].tolist() == [1, 2]
    assert result.min_margin == 2.0


def test_pose_change_is_cheaper_than_any_gripper_move():
    # Grasp 0 works at pose 0 for op 0 and at pose 1 for op 1: one pose change, no moves,
    # rather than staying at pose 0 and regrasping to grasp 1.
    stable = np.zeros((2, 2, 2), dtype=bool)
    stable[0, 0, 0] = True
    stable[1, 1, 0] = True
    stable[1, 0, 1] = True
    result = min_regrasp_sequence(stable, poses=True)
    assert (result.cost, result.pose_changes) == (0, 1)
    assert result.configs.tolist() == [[0, 0], [1, 0]]
    assert result.min_margin is None


def test_infeasible_operations_are_named():
    stable = np.ones((4, 2, 2), dtype=bool)
    stable[1] = False
    stable[3] = False
    margin = np.full((4, 2, 2), 1.5, dtype=np.float32)
    margin[1] = 0.25
    margin[3] = 0.5
    margin[3, 1, 0] = 0.75
    with pytest.raises(InfeasibleTaskError, match=r"operations \[1, 3\]") as info:
        min_regrasp_sequence(stable, margin)
    assert info.value.operations == (1, 3)
    assert info.value.best_margins == (0.25, 0.75)
    with pytest.raises(InfeasibleTaskError, match="no margins were given"):
        min_regrasp_sequence(stable)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(stable=np.ones((2, 3, 3, 3, 3), bool)), "stable must have shape"),
        (dict(stable=np.full((2, 3), 0.5)), "boolean"),
        (dict(stable=np.ones((2, 3), bool), margin=np.ones((2, 4))), "margin has shape"),
        (
            dict(stable=np.ones((2, 3), bool), margin=np.array([[1, np.nan, 1], [1, 1, 1]])),
            r"NaN or inf at operations \[0\]",
        ),
        (dict(stable=np.ones((2, 3, 2), bool), initial=(0, 5)), "initial right index 5"),
        (dict(stable=np.ones((2, 3, 2), bool), initial=(0,)), "initial must hold 2"),
    ],
)
def test_bad_input_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        min_regrasp_sequence(**kwargs)


def test_baselines_never_beat_the_dp():
    rng = np.random.default_rng(3)
    for shape, poses in CASES[:4]:  # the shapes above: no new compilations
        for with_initial in (False, True):
            for _ in range(15):
                stable, margin = _random_problem(rng, shape, density=0.4)
                initial = (
                    tuple(int(rng.integers(0, n)) for n in shape[1:]) if with_initial else None
                )
                dp = min_regrasp_sequence(stable, margin, initial, poses=poses)
                for baseline in (greedy_sequence, naive_sequence):
                    seq = baseline(stable, margin, initial, poses=poses)
                    _check_sequence(seq, stable, margin, initial, poses)
                    assert dp.cost <= seq.cost


def test_greedy_and_naive_on_a_known_case():
    # Dual arm, 3 x 3 grasps, 4 operations. (1, 1) lasts ops 0-2, so greedy takes it and must
    # then change both grippers to (0, 2) for op 3; the DP holds (0, 0) for ops 0-1 and moves
    # only the right gripper to (0, 2).
    stable = np.zeros((4, 3, 3), dtype=bool)
    margin = np.zeros((4, 3, 3), dtype=np.float32)
    for i, cells in enumerate([[(0, 0), (1, 1)], [(0, 0), (1, 1)], [(1, 1), (0, 2)], [(0, 2)]]):
        for c in cells:
            stable[(i,) + c] = True
            margin[(i,) + c] = 1.5
    margin[0, 0, 0] = margin[1, 1, 1] = margin[2, 0, 2] = 3.0  # naive's picks
    greedy = greedy_sequence(stable, margin)
    assert greedy.configs.tolist() == [[1, 1], [1, 1], [1, 1], [0, 2]]
    assert greedy.cost == 2
    naive = naive_sequence(stable, margin)
    assert naive.configs.tolist() == [[0, 0], [1, 1], [0, 2], [0, 2]]
    assert naive.cost == 4
    dp = min_regrasp_sequence(stable, margin)
    assert dp.configs.tolist() == [[0, 0], [0, 0], [0, 2], [0, 2]]
    assert dp.cost == 1 and dp.min_margin == 1.5


def test_dp_compiles_once_per_shape():
    rng = np.random.default_rng(11)
    stable, margin = _random_problem(rng, (5, 7, 6))
    min_regrasp_sequence(stable, margin)
    size = _dp._cache_size()
    for _ in range(3):
        stable, margin = _random_problem(rng, (5, 7, 6))
        min_regrasp_sequence(stable, margin, initial=(1, 2))
        min_regrasp_sequence(stable, margin)
    assert _dp._cache_size() == size


def test_feasibility_tensor_scatters_valid_configurations_only():
    rng = np.random.default_rng(5)
    n_ops, n_poses, n_left, n_right = 3, 2, 4, 5
    every = np.array(list(itertools.product(range(n_poses), range(n_left), range(n_right))))
    chosen = every[rng.choice(len(every), size=12, replace=False)]
    margin = rng.uniform(0.0, 2.0, size=(n_ops, 12)).astype(np.float32)
    stable, dense = feasibility_tensor(
        margin,
        chosen[:, 0],
        chosen[:, 1],
        chosen[:, 2],
        n_poses=n_poses,
        n_left=n_left,
        n_right=n_right,
    )
    assert stable.shape == dense.shape == (n_ops, n_poses, n_left, n_right)
    assert stable.sum() == (margin >= 1).sum()
    listed = np.zeros((n_poses, n_left, n_right), bool)
    for j, (p, a, b) in enumerate(chosen):
        listed[p, a, b] = True
        np.testing.assert_array_equal(dense[:, p, a, b], margin[:, j])
        np.testing.assert_array_equal(stable[:, p, a, b], margin[:, j] >= 1)
    assert not stable[:, ~listed].any() and not dense[:, ~listed].any()
    with pytest.raises(ValueError, match="duplicate"):
        feasibility_tensor(
            margin[:, :2],
            np.array([0, 0]),
            np.array([1, 1]),
            np.array([2, 2]),
            n_poses=1,
            n_left=4,
            n_right=5,
        )
    with pytest.raises(ValueError, match="left indices"):
        feasibility_tensor(
            margin[:, :1],
            np.array([0]),
            np.array([9]),
            np.array([0]),
            n_poses=1,
            n_left=4,
            n_right=5,
        )


def test_lazy_replanning_finds_the_best_executable_sequence():
    # A mock "regrasp in the air" rejects a fixed pseudo-random half of all changes; lazy
    # re-planning must end at the brute-force optimum over sequences of executable changes.
    rng = np.random.default_rng(17)
    shape = (4, 2, 3, 3)
    for trial in range(8):
        stable, margin = _random_problem(rng, shape, density=0.5)
        bad = lambda s, t: hash((trial, s, t)) % 2 == 0  # noqa: E731
        calls = []

        def transition_of(before_op, src, dst):
            calls.append((src, dst))
            return None if bad(src, dst) else ("ok", before_op)

        states = [list(map(tuple, np.argwhere(stable[i]))) for i in range(shape[0])]
        forbidden = {
            s: [(a, b) for a in states[s - 1] for b in states[s] if a != b and bad(a, b)]
            for s in range(1, shape[0])
        }
        best = _brute_force(stable, margin, None, True, forbidden)
        if best is None:
            with pytest.raises(InfeasibleTaskError):
                executable_sequence(stable, margin, transition_of, poses=True)
            continue
        seq, found, replans = executable_sequence(stable, margin, transition_of, poses=True)
        assert (seq.cost, seq.pose_changes, -seq.min_margin) == best
        changes = [
            i for i in range(1, shape[0]) if tuple(seq.configs[i - 1]) != tuple(seq.configs[i])
        ]
        assert [t[1] for t in found] == changes
        # a rejected change is forbidden, so never proposed again
        rejected = [c for c in calls if bad(*c)]
        assert len(rejected) == len(set(rejected))
        assert (replans == 0) == (not rejected)
