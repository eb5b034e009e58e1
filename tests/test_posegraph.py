"""Known-answer tests for methods/posegraph.py: exact recovery without noise, robustness, graph beats chain."""

from __future__ import annotations

import numpy as np

from harness.core.geometry import invert_pose, make_pose, rotation_angle_between, so3_exp
from methods.flow.posegraph import average_rotations, chain_poses, pose_graph, solve_translations, window_edges


def _trajectory(n: int, rng: np.random.Generator) -> np.ndarray:
    """A smooth random trajectory of n world_from_cam poses."""
    omegas = np.cumsum(rng.normal(0, 0.05, (n, 3)), 0)
    centres = np.cumsum(rng.normal(0, 0.3, (n, 3)) + [0.2, 0, 0.5], 0)
    return make_pose(so3_exp(omegas), centres)


def _relative(world_from_cam: np.ndarray, edges: np.ndarray) -> np.ndarray:
    return np.stack([invert_pose(world_from_cam[i]) @ world_from_cam[j] for i, j in edges])


def test_window_edges():
    assert window_edges(4, 2).tolist() == [[0, 1], [0, 2], [1, 2], [1, 3], [2, 3]]
    assert window_edges(1, 3).shape == (0, 2)


def test_chain_noise_free_is_exact():
    rng = np.random.default_rng(0)
    T = _trajectory(12, rng)
    steps = _relative(T, np.array([(k, k + 1) for k in range(11)]))
    assert np.allclose(chain_poses(T[0], steps), T, atol=1e-9)


def test_pose_graph_noise_free_is_exact():
    rng = np.random.default_rng(1)
    T = _trajectory(15, rng)
    edges = window_edges(15, 3)
    est, registered = pose_graph(15, edges, _relative(T, edges), anchor=0, anchor_world_from_cam=T[0])
    assert registered.all()
    assert np.allclose(est, T, atol=1e-7)


def test_rotation_averaging_anchor_and_unconnected():
    rng = np.random.default_rng(2)
    T = _trajectory(6, rng)
    edges = np.array([(0, 1), (1, 2), (3, 4)])  # 3, 4 and 5 are not connected to the anchor 2
    R, connected = average_rotations(6, edges, _relative(T, edges)[:, :3, :3], anchor=2, anchor_R=T[2, :3, :3])
    assert connected.tolist() == [True, True, True, False, False, False]
    assert np.allclose(R[:3], T[:3, :3, :3], atol=1e-9)
    assert np.isnan(R[3:]).all()
    est, registered = pose_graph(6, edges, _relative(T, edges), anchor=2, anchor_world_from_cam=T[2])
    assert registered.tolist() == [True, True, True, False, False, False]
    assert np.isnan(est[3:]).all()


def test_rotation_averaging_rejects_an_outlier_edge():
    rng = np.random.default_rng(3)
    T = _trajectory(10, rng)
    edges = window_edges(10, 3)
    rel = _relative(T, edges)[:, :3, :3].copy()
    rel[4] = so3_exp(np.array([0.0, 1.0, 0.0])) @ rel[4]  # one edge off by 57 degrees
    R, _ = average_rotations(10, edges, rel, anchor=0, anchor_R=T[0, :3, :3])
    err_deg = np.rad2deg(rotation_angle_between(R, T[:, :3, :3]))
    assert err_deg.max() < 0.5, err_deg  # Cauchy IRLS down-weights the outlier to (nearly) nothing


def test_translations_with_known_rotations():
    rng = np.random.default_rng(4)
    T = _trajectory(8, rng)
    edges = window_edges(8, 2)
    rel = _relative(T, edges)
    c = solve_translations(T[:, :3, :3], edges, rel[:, :3, 3], anchor=0, anchor_centre=T[0, :3, 3])
    assert np.allclose(c, T[:, :3, 3], atol=1e-8)


def test_graph_beats_chain_on_known_noise():
    """Independent noise on every edge: the windowed graph drifts far less than the chain (mean over 10 runs)."""
    n, window = 30, 4
    ratios = []
    for seed in range(10):
        rng = np.random.default_rng(100 + seed)
        T = _trajectory(n, rng)
        edges = window_edges(n, window)
        rel = _relative(T, edges)
        noisy = np.stack([
            make_pose(r[:3, :3] @ so3_exp(rng.normal(0, np.deg2rad(1.0), 3)),
                      r[:3, 3] + rng.normal(0, 0.03, 3))
            for r in rel
        ])
        seq = np.array([e for e, (i, j) in enumerate(edges) if j == i + 1])
        chain = chain_poses(T[0], noisy[seq])
        graph, _ = pose_graph(n, edges, noisy, anchor=0, anchor_world_from_cam=T[0])

        def centre_rmse(est):
            return float(np.sqrt(np.mean(np.sum((est[:, :3, 3] - T[:, :3, 3]) ** 2, 1))))

        ratios.append(centre_rmse(graph) / centre_rmse(chain))
    assert np.mean(ratios) < 0.5, ratios


def test_translations_from_directions_fix_lengths_on_a_non_collinear_window():
    """Directions exact, lengths 30 % wrong: with a weak length prior the directions of a window fix the shape
    (up to the global scale, which only the lengths give)."""
    from methods.flow.posegraph import solve_translations_directions

    rng = np.random.default_rng(5)
    T = _trajectory(12, rng)
    edges = window_edges(12, 3)
    rel = _relative(T, edges)
    t_bad = rel[:, :3, 3] * rng.uniform(0.7, 1.3, (len(edges), 1))
    c_dir = solve_translations_directions(T[:, :3, :3], edges, t_bad, 1e-3, anchor=0, anchor_centre=T[0, :3, 3])
    c_vec = solve_translations(T[:, :3, :3], edges, t_bad, anchor=0, anchor_centre=T[0, :3, 3])
    err_dir = np.linalg.norm(c_dir - T[:, :3, 3], axis=1).max()
    err_vec = np.linalg.norm(c_vec - T[:, :3, 3], axis=1).max()
    assert err_dir < 0.6 * err_vec, (err_dir, err_vec)  # the global scale still rests on the noisy lengths
    exact = solve_translations_directions(T[:, :3, :3], edges, rel[:, :3, 3], 0.02, anchor=0,
                                          anchor_centre=T[0, :3, 3])
    assert np.allclose(exact, T[:, :3, 3], atol=1e-6)


def test_pose_graph_translation_weights_apart_from_rotation_weights():
    """Edges whose translations are all 30 % too long but whose rotations are right: zero translation weights keep
    them out of the centre solve only, and the exact answer comes back; with one weight for both they bias the
    centres (too many to be rejected as outliers)."""
    rng = np.random.default_rng(6)
    T = _trajectory(10, rng)
    edges = window_edges(10, 2)
    rel = _relative(T, edges)
    long_edges = edges[:, 1] - edges[:, 0] == 2
    rel[long_edges, :3, 3] *= 1.3
    w_trans = np.where(long_edges, 0.0, 1.0)
    est, registered = pose_graph(10, edges, rel, np.ones(len(edges)), anchor=0, anchor_world_from_cam=T[0],
                                 translation_weights=w_trans)
    assert registered.all() and np.allclose(est, T, atol=1e-7)
    biased, _ = pose_graph(10, edges, rel, np.ones(len(edges)), anchor=0, anchor_world_from_cam=T[0])
    assert np.abs(biased[:, :3, 3] - T[:, :3, 3]).max() > 1e-2
