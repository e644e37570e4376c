import numpy as np
import pytest

from palm.data import annotators as A


def test_missing_model_fails_with_a_clear_message():
    with pytest.raises(A.AnnotatorUnavailable, match=r"CoTracker \(tracker\) is not available.*AnnotationFiles"):
        A.require("tracker")
    with pytest.raises(ValueError, match="role: expected one of"):
        A.require("oracle")


def test_registered_adapter_is_checked_against_its_protocol(monkeypatch):
    monkeypatch.setattr(A, "_REGISTRY", {})

    class Tracker:
        def track(self, video, queries):
            T, N = len(video), len(queries)
            return np.zeros((T, N, 2), np.float32), np.ones((T, N), bool)

    A.register("tracker", Tracker)
    tr, vis = A.require("tracker").track(np.zeros((4, 8, 8, 3), np.uint8), np.zeros((5, 3)))
    assert tr.shape == (4, 5, 2) and vis.shape == (4, 5)
    A.register("segmenter", Tracker)
    with pytest.raises(TypeError, match="does not implement Segmenter"):
        A.require("segmenter")


def test_annotation_files_round_trip_and_labels(tmp_path):
    T, C, H, W = 6, 1, 16, 16
    masks = np.zeros((T, C, H, W), bool)
    masks[:, :, 4:6, 4:6] = True
    contact = np.full((T, C, 2, 2), np.nan, np.float32)
    contact[2, 0, 0] = [8, 3]
    spatial = np.full((T, C, 3, 2), np.nan, np.float32)
    spatial[:, 0, 0] = [5, 5]
    spatial[:, 0, 1] = [40, 5]  # off-image: invalid
    tracks = np.zeros((C, T, 2, 2), np.float32)
    tracks[0, :, 0] = np.stack([np.arange(T) * 2.0, np.full(T, 10.0)], 1)  # moving right 2 px/step
    tracks[0, :, 1] = [1, 1]
    files = A.AnnotationFiles(tmp_path)
    files.save(0, masks=masks, contact_points=contact, spatial_points=spatial, tracks=tracks, visible=np.ones((C, T, 2), bool))
    ann = files.load(0)
    lab = A.labels_from_annotations(ann, (H, W), A.LabelParams(chunk=2, delta=1, heatmap_sigma=1.0, motion_threshold=3.0, track_radius=0))
    assert lab["global_mask"].dtype == np.uint8 and lab["global_mask"][0, 0, 4, 4] == 1
    assert lab["local_heatmap"][2, 0, 3, 8] == pytest.approx(1.0) and lab["local_heatmap"][1].max() == 0
    assert lab["contact_valid"][2, 0].tolist() == [True, False]
    assert lab["spatial_valid"][0, 0].tolist() == [True, False, False]
    assert lab["spatial_points"][0, 0, 1].tolist() == [0, 0]
    # frame 4: window [4-2-1, 4] = [1, 4], moving track at x=8 -> drawn; static track never
    assert lab["dynamic_mask"][4, 0, 10, 8] == 1 and lab["dynamic_mask"][4, 0].sum() == 1
    assert lab["dynamic_mask"][0, 0].sum() == 0  # no motion yet within [0, 0]
    with pytest.raises(FileNotFoundError, match="episode 3"):
        files.load(3)
    with pytest.raises(ValueError, match="unknown keys"):
        files.save(1, boxes=np.zeros(3))


def test_label_dataset_adds_labels_from_files(tmp_path, episode_factory):
    from palm.data import EpisodeDataset, WindowSampler, write_dataset

    write_dataset(tmp_path / "raw", [episode_factory(T=6, labels=False), episode_factory(T=4, labels=False)])
    files = A.AnnotationFiles(tmp_path)
    masks = np.zeros((6, 2, 16, 16), bool)
    masks[:, 0, 3, 3] = True
    files.save(0, masks=masks)  # episode 1 has no annotations: stays unlabelled
    A.label_dataset(tmp_path / "raw", tmp_path, tmp_path / "lab")
    ds = EpisodeDataset(tmp_path / "lab")
    assert ds.episode(0).has_labels and not ds.episode(1).has_labels
    assert ds.meta["labelled_from"]["annotations"] == str(tmp_path.resolve())
    x = WindowSampler(ds, map_size=16)[0]
    assert x["has_labels"] and x["global_mask"][0, 0, 3, 3] == 1 and x["global_mask"][0, 1].max() == 0
