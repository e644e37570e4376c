import numpy as np
import pytest

from palm.data import labels as L


def test_progress_interpolates_between_anchors():
    p = L.progress_from_keyframes(9, [(0, 0.0), (4, 0.5), (8, 1.0)])
    np.testing.assert_allclose(p, np.arange(9) / 8, atol=1e-7)
    assert p.dtype == np.float32


def test_progress_holds_before_first_and_after_last_anchor():
    p = L.progress_from_keyframes(6, [(2, 0.2), (3, 0.8)])
    np.testing.assert_allclose(p, [0.2, 0.2, 0.2, 0.8, 0.8, 0.8], atol=1e-7)


@pytest.mark.parametrize(
    "anchors, field",
    [([(0, 0.5), (2, 0.2)], "must not decrease"), ([(3, 0.1), (3, 0.2)], "strictly increasing"), ([(0, 1.5)], r"\[0, 1\]"), ([(9, 0.1)], r"\[0, 4\]")],
)
def test_progress_rejects_bad_anchors(anchors, field):
    with pytest.raises(ValueError, match=field):
        L.progress_from_keyframes(5, anchors)


def test_stage_progress_with_grasp_keyframe():
    # subtask 0: steps 0..4 with grasp contact at step 2 = 0.8; subtask 1: steps 5..7; then hold.
    stage, prog = L.stage_progress(10, [4, 7], anchors=[[(2, 0.8)], []])
    assert stage.tolist() == [0, 0, 0, 0, 0, 1, 1, 1, 1, 1]
    np.testing.assert_allclose(prog, [0, 0.4, 0.8, 0.9, 1.0, 0, 0.5, 1.0, 1.0, 1.0], atol=1e-6)


def test_stage_progress_rejects_anchor_outside_its_subtask():
    with pytest.raises(ValueError, match=r"anchors\[1\]"):
        L.stage_progress(10, [4, 7], anchors=[[], [(3, 0.5)]])


def test_gaussian_heatmap_peak_and_width():
    h = L.gaussian_heatmap(np.array([[5.0, 3.0]]), (8, 12), sigma=2.0)
    assert h.shape == (8, 12)
    assert h[3, 5] == pytest.approx(1.0)
    assert np.unravel_index(h.argmax(), h.shape) == (3, 5)
    # one sigma away along x: exp(-1/2)
    assert h[3, 7] == pytest.approx(np.exp(-0.5), rel=1e-6)
    assert h[3, 3] == pytest.approx(np.exp(-0.5), rel=1e-6)
    # diagonal (1, 1) pixel: exp(-2 / 8)
    assert h[4, 6] == pytest.approx(np.exp(-0.25), rel=1e-6)


def test_gaussian_heatmap_max_of_points_and_validity():
    pts = np.array([[1.0, 1.0], [6.0, 6.0], [3.0, 3.0]])
    h = L.gaussian_heatmap(pts, (8, 8), sigma=1.0, valid=np.array([True, True, False]))
    assert h[1, 1] == pytest.approx(1.0) and h[6, 6] == pytest.approx(1.0)
    assert h[3, 3] < 0.02  # the invalid point drew nothing
    assert h.max() <= 1.0
    assert not L.gaussian_heatmap(pts, (8, 8), 1.0, valid=np.zeros(3, bool)).any()


def _tracks():
    """Three tracks over 5 steps: 0 static, 1 moves 2 px/step right, 2 jitters +-0.4 px."""
    T = 5
    tr = np.zeros((T, 3, 2))
    tr[:, 0] = [2, 2]
    tr[:, 1, 0] = 4 + 2 * np.arange(T)
    tr[:, 1, 1] = 8
    tr[:, 2] = [12, 12]
    tr[1::2, 2, 0] += 0.4
    vis = np.ones((T, 3), bool)
    return tr, vis


def test_moving_tracks_threshold_on_cumulative_displacement():
    tr, vis = _tracks()
    # track 1 moved 8 px over steps 0..4; track 2's jitter sums to 1.6 px
    assert L.moving_tracks(tr, vis, 0, 4, threshold=3.0).tolist() == [False, True, False]
    assert L.moving_tracks(tr, vis, 0, 4, threshold=1.0).tolist() == [False, True, True]
    assert L.moving_tracks(tr, vis, 0, 1, threshold=3.0).tolist() == [False, False, False]


def test_moving_tracks_ignores_occluded_steps():
    tr, vis = _tracks()
    vis[1:, 1] = False  # track 1 hidden after step 0: no visible displacement pair
    assert not L.moving_tracks(tr, vis, 0, 4, threshold=1.0)[1]


def test_dynamic_mask_rasterizes_moving_tracks_at_t_plus_n():
    tr, vis = _tracks()
    m = L.dynamic_mask_from_tracks(tr, vis, t=1, n=3, delta=1, threshold=3.0, size=(16, 20), radius=1)
    # window [0, 4]; track 1 is at (x=12, y=8) at step 4
    assert m.dtype == np.uint8
    ys, xs = np.nonzero(m)
    assert set(zip(ys.tolist(), xs.tolist())) == {(8, 12), (7, 12), (9, 12), (8, 11), (8, 13)}
    # static and jittering tracks are not drawn
    assert m[2, 2] == 0 and m[12, 12] == 0


def test_dynamic_mask_drops_tracks_invisible_at_target():
    tr, vis = _tracks()
    vis[4, 1] = False
    m = L.dynamic_mask_from_tracks(tr, vis, t=1, n=3, delta=1, threshold=3.0, size=(16, 20), radius=1)
    assert not m.any()


def test_dynamic_masks_for_frames_matches_single_frame_version():
    tr, vis = _tracks()
    allm = L.dynamic_masks_for_frames(tr, vis, n=2, delta=1, threshold=3.0, size=(16, 20), radius=1)
    for k in range(5):
        t = k - 2
        if t < 0:
            # window [0, k] with t+n = k, the same as clamping the start
            single = L.rasterize_points(tr[k][L.moving_tracks(tr, vis, 0, k, 3.0) & vis[k]], (16, 20), 1)
        else:
            single = L.dynamic_mask_from_tracks(tr, vis, t=t, n=2, delta=1, threshold=3.0, size=(16, 20), radius=1)
        np.testing.assert_array_equal(allm[k], single)


def test_project_points_pinhole():
    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    M = np.eye(4)
    uv, front = L.project_points(np.array([[0, 0, 2.0], [0.2, -0.1, 1.0], [0, 0, -1.0]]), K, M)
    np.testing.assert_allclose(uv[0], [32, 24])
    np.testing.assert_allclose(uv[1], [52, 14])
    assert front.tolist() == [True, True, False] and np.isnan(uv[2]).all()


def test_normalize_points_maps_pixel_edges_to_unit_square():
    pts = np.array([[-0.5, -0.5], [127.5, 63.5], [63.5, 31.5]])
    np.testing.assert_allclose(L.normalize_points(pts, (64, 128)), [[0, 0], [1, 1], [0.5, 0.5]])


def test_resize_map_area_keeps_coverage():
    m = np.zeros((8, 8), np.uint8)
    m[0, 0] = 1  # one pixel of a 4x4 cell
    r = L.resize_map(m, 2)
    np.testing.assert_allclose(r, [[1 / 16, 0], [0, 0]])
    assert L.resize_map(np.ones((4, 4)), 4).tolist() == np.ones((4, 4)).tolist()


def test_resize_image_area_average():
    img = np.zeros((4, 4, 3), np.uint8)
    img[:2, :2] = 200
    r = L.resize_image(img, 2)
    assert r.dtype == np.uint8 and r[0, 0].tolist() == [200] * 3 and r[1, 1].tolist() == [0] * 3


def test_resize_stack_equals_one_by_one():
    rng = np.random.default_rng(0)
    maps = rng.uniform(0, 1, (5, 16, 16)).astype(np.float32)
    np.testing.assert_allclose(L.resize_stack(maps, 4), np.stack([L.resize_map(m, 4) for m in maps]), atol=1e-6)
    imgs = rng.integers(0, 255, (3, 16, 16, 3), dtype=np.uint8)
    # OpenCV's many-channel path may round uint8 differently by 1
    np.testing.assert_allclose(L.resize_stack(imgs, 8).astype(int), np.stack([L.resize_image(im, 8) for im in imgs]).astype(int), atol=1)
    big = rng.uniform(0, 1, (600, 8, 8)).astype(np.float32)  # more channels than one cv2.resize call takes
    np.testing.assert_allclose(L.resize_stack(big, 2)[599], L.resize_map(big[599], 2), atol=1e-6)


def test_progress_falls_back_only_when_allowed():
    from palm.data.labels import progress_from_keyframes

    with pytest.raises(ValueError, match="must not decrease"):
        progress_from_keyframes(7, [(0, 0.0), (2, 0.5), (4, 0.0), (6, 1.0)])
    p = progress_from_keyframes(7, [(0, 0.0), (2, 0.5), (4, 0.0), (6, 1.0)], fallbacks=True)
    np.testing.assert_allclose(p, [0.0, 0.25, 0.5, 0.25, 0.0, 0.5, 1.0])


def test_a_failed_miss_anchors_progress_back_to_zero():
    from palm.data.labels import MISS_PROGRESS, PROGRESS_ANCHORS, stage_progress, subtask_anchors

    keyframes = [{"step": 0, "kind": "miss_start", "subtask": 0}, {"step": 4, "kind": "miss_close", "subtask": 0},
                 {"step": 6, "kind": "miss_lift", "subtask": 0}, {"step": 8, "kind": "retry", "subtask": 0},
                 {"step": 12, "kind": "grasp_contact", "subtask": 0}, {"step": 18, "kind": "release", "subtask": 1}]
    ends = [15, 20]
    anchors = subtask_anchors(keyframes, ends)
    assert anchors == [[(4, MISS_PROGRESS), (8, 0.0), (12, PROGRESS_ANCHORS["grasp_contact"])],
                       [(18, PROGRESS_ANCHORS["release"])]]
    stage, progress = stage_progress(21, ends, anchors, fallbacks=True)
    assert progress[4] == MISS_PROGRESS and progress[8] == 0.0 and progress[15] == 1.0 and progress[16] == 0.0
    assert (np.diff(progress[4:9]) < 0).all()  # it falls while the empty hand closes and lifts
    # a grasp contact during the miss itself (touched, not held) is not the successful attempt's anchor
    touched = keyframes[:2] + [{"step": 5, "kind": "grasp_contact", "subtask": 0}] + keyframes[2:]
    assert subtask_anchors(touched, ends) == anchors
    # a miss that grasped after all (no retry) keeps the ordinary anchors
    assert subtask_anchors(keyframes[:3] + [{"step": 7, "kind": "grasp_contact", "subtask": 0}], ends) == [
        [(7, PROGRESS_ANCHORS["grasp_contact"])], []]


def test_miss_rows_drop_the_approach_and_the_close_with_the_chunk_before():
    from palm.data.labels import miss_rows

    kf = {"miss_start": np.array([10, 40]), "miss_lift": np.array([15, 43]), "retry": np.array([17, 45])}
    assert miss_rows(kf, 3).tolist() == [8, 9, 10, 11, 12, 13, 14, 38, 39, 40, 41, 42]
    assert miss_rows({"miss_start": np.array([0]), "miss_lift": np.array([2])}, 3).tolist() == [0, 1]
    assert miss_rows({"subtask_end": np.array([5])}, 3).tolist() == []
    with pytest.raises(ValueError, match="miss_lift"):
        miss_rows({"miss_start": np.array([1, 5]), "miss_lift": np.array([3])}, 3)
