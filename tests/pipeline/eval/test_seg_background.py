import numpy as np

from pipeline.eval.seg_background import plot_scene_scores, scene_keep


def test_kept_shares_per_scene_by_hand():
    # two frames of scene 0, one of scene 1; 4 patches each: object (fg >= 0.5), furniture (fg 0), mixed
    fg = np.array([[1.0, 0.6, 0.0, 0.2], [1.0, 0.0, 0.0, 0.0], [0.5, 0.0, 0.0, 0.9]])
    keep = np.array([[True, False, True, True], [True, False, False, True], [False, True, False, True]])
    score = np.arange(12, dtype=np.float32).reshape(3, 4)
    out = scene_keep(fg, keep, score, np.array([0, 0, 1]), np.array([0.1, 0.2]))
    assert [s.scene for s in out] == [0, 1] and [s.frames for s in out] == [2, 1]
    s0, s1 = out
    assert s0.object_kept == 2 / 3  # patches (0,0), (0,1), (1,0): kept, dropped, kept
    assert s0.furniture_kept == 2 / 4  # (0,2), (1,1), (1,2), (1,3): (0,2) and (1,3) kept
    assert s1.object_kept == 1 / 2 and s1.furniture_kept == 1 / 2
    np.testing.assert_array_equal(s1.furniture_scores, [9, 10])
    assert "scene 1 (1 frames, threshold +0.200)" in s1.line()


def test_score_plot_is_written(tmp_path):
    fg = np.array([[1.0, 0.0, 0.0, 1.0]])
    out = scene_keep(fg, fg > 0, np.array([[-0.1, 0.2, 0.3, 0.0]]), np.zeros(1), np.array([0.05]))
    path = plot_scene_scores(out, "t", tmp_path / "b.png")
    assert path.stat().st_size > 1000
