import numpy as np
import pytest

from pipeline.core.errors import ConfigError
from schemas.specs import spec
from stages.describe import slot_label_ids
from stages.track import STAGE, Params, compute, fit, tracked_masks

GH = GW = 16
D = 8


def _episode(boxes_per_frame, feature_of, episode=0, seed=0):
    """Stage inputs for one episode: per frame a list of (object, r0, r1, c0, c1) boxes.

    Labels are 1..n by decreasing area, as cluster writes them, so an object's label
    changes whenever the areas reorder; slots are the object's feature plus noise.
    """
    rng = np.random.default_rng(seed)
    t_len = len(boxes_per_frame)
    labels = np.zeros((t_len, GH, GW), np.int8)
    slots = np.zeros((t_len, 8, D), np.float32)
    valid = np.zeros((t_len, 8), bool)
    truth = np.zeros((t_len, GH, GW), np.int64)
    for t, boxes in enumerate(boxes_per_frame):
        order = sorted(boxes, key=lambda b: -(b[2] - b[1]) * (b[4] - b[3]))
        for lab, (obj, r0, r1, c0, c1) in enumerate(order, start=1):
            labels[t, r0:r1, c0:c1] = lab
            truth[t, r0:r1, c0:c1] = obj
        for s, j in enumerate(slot_label_ids(labels[t], 8)):
            obj = int(np.bincount(truth[t][labels[t] == j]).argmax())
            slots[t, s] = feature_of[obj] + 0.05 * rng.standard_normal(D)
            valid[t, s] = True
    inputs = {
        "cluster/labels": labels,
        "describe/slots": slots,
        "describe/valid": valid,
        "frames/episode_index": np.full(t_len, episode, np.int64),
        "frames/frame_index": np.arange(t_len, dtype=np.int64),
    }
    return inputs, truth


def _features(n, seed=1):
    return {i: np.random.default_rng(seed + i).standard_normal(D) for i in range(1, n + 1)}


def _run(inputs, p=None):
    p = p or Params()
    state = fit(p, inputs)
    out = compute(p, inputs, state)
    for name, arr in out.items():
        spec(name).check(arr)
    return out


def _ids_of(out_labels, truth, obj):
    return [
        int(np.bincount(lab[tr == obj]).argmax()) for lab, tr in zip(out_labels, truth) if (tr == obj).any()
    ]


def test_an_object_moving_across_the_frame_keeps_one_id():
    # object 1 (4x3) slides left to right while object 2 shrinks from 5x5 to 3x3: the
    # per-frame labels of the two swap as their areas reorder
    frames = []
    for t in range(8):
        size = 5 - (t // 3)
        frames.append([(1, 2, 6, 1 + t, 4 + t), (2, 10, 10 + size, 10, 10 + size)])
    inputs, truth = _episode(frames, _features(2))
    per_frame = _ids_of(inputs["cluster/labels"], truth, 1)
    assert len(set(per_frame)) == 2  # the scene is a real test: cluster's labels do change
    out = _run(inputs, Params(merge=False))
    for obj in (1, 2):
        ids = _ids_of(out["track/labels"], truth, obj)
        assert len(set(ids)) == 1 and ids[0] > 0
    assert _ids_of(out["track/labels"], truth, 1)[0] != _ids_of(out["track/labels"], truth, 2)[0]


def test_fragments_that_move_together_merge_and_a_still_neighbour_does_not():
    # an arm in two fragments (1 above 2, touching) moves right; object 3 stays put beside
    # the path and touches fragment 2 in the last frames
    feats = _features(3)
    frames = [[(1, 2, 5, 1 + t, 5 + t), (2, 5, 8, 1 + t, 4 + t), (3, 5, 9, 10, 13)] for t in range(7)]
    inputs, truth = _episode(frames, feats)
    out = _run(inputs)
    arm1, arm2, still = (_ids_of(out["track/labels"], truth, o) for o in (1, 2, 3))
    assert set(arm1) == set(arm2) and len(set(arm1)) == 1
    assert len(set(still)) == 1 and still[0] != arm1[0]
    apart = _run(inputs, Params(merge=False))
    assert _ids_of(apart["track/labels"], truth, 1)[0] != _ids_of(apart["track/labels"], truth, 2)[0]


def _moving_of(truth, moving_objects):
    """motion/moving (T, GH·GW): 1 on the patches of `moving_objects`, 0 elsewhere."""
    return np.isin(truth, list(moving_objects)).reshape(truth.shape[0], -1).astype(np.float16)


def test_touching_segments_that_both_move_are_one_body_and_a_still_neighbour_is_not():
    # the rod (1) and the hand (2) of one arm look unlike each other, so the slots keep them apart
    # tracks; a cup (3) against the hand reads still to stage motion; the arm moves right, then stops
    frames = [[(1, 0, 4, 4 + t, 6 + t), (2, 4, 7, 3 + t, 8 + t), (3, 4, 8, 8 + t, 11 + t)] for t in range(4)]
    inputs, truth = _episode(frames, _features(3))
    moving = _moving_of(truth, {1, 2})
    moving[3] = 0  # the arm paused in the last frame: nothing moves there
    with_motion = {**inputs, "motion/moving": moving}
    out = _run(with_motion, Params(merge=False))
    rod, hand, cup = (_ids_of(out["track/labels"], truth, o) for o in (1, 2, 3))
    assert rod[:3] == hand[:3]  # one body while it moves
    assert rod[3] != hand[3]  # a still frame joins nothing
    assert all(c not in (r, h) for c, r, h in zip(cup, rod, hand))  # the still cup keeps its own id
    apart = _run(with_motion, Params(merge=False, join_moving=False))
    assert _ids_of(apart["track/labels"], truth, 1)[0] != _ids_of(apart["track/labels"], truth, 2)[0]
    no_cue = _run({**inputs, "motion/moving": np.full_like(moving, np.nan)}, Params(merge=False))
    assert _ids_of(no_cue["track/labels"], truth, 1)[0] != _ids_of(no_cue["track/labels"], truth, 2)[0]


def test_moving_segments_that_do_not_touch_stay_apart():
    frames = [[(1, 2, 5, 1 + t, 4 + t), (2, 7, 10, 1 + t, 4 + t)] for t in range(4)]
    inputs, truth = _episode(frames, _features(2))
    out = _run({**inputs, "motion/moving": _moving_of(truth, {1, 2})}, Params(merge=False))
    assert _ids_of(out["track/labels"], truth, 1)[0] != _ids_of(out["track/labels"], truth, 2)[0]


def _carry_episode(bridge: bool):
    """A rod (1) over a hand (2) moves right towards a cup (3) resting apart (frames 0-5), then the
    hand carries the cup (6-9), the three touching and moving. With `bridge`, a strap (4) under the
    hand and the cup while carried touches both and is never apart from either."""
    frames = []
    for t in range(10):
        if t < 6:
            frames.append([(1, 0, 4, 1 + t, 4 + t), (2, 4, 7, t, 5 + t), (3, 4, 7, 12, 15)])
        else:
            d = t - 6
            boxes = [(1, 0, 4, 7 + d, 10 + d), (2, 4, 7, 7 + d, 12 + d), (3, 4, 7, 12 + d, 15 + d)]
            frames.append(boxes + ([(4, 7, 8, 8 + d, 14 + d)] if bridge else []))
    inputs, truth = _episode(frames, _features(4))
    moving = _moving_of(truth, {1, 2, 4})
    moving[6:] = _moving_of(truth[6:], {1, 2, 3, 4})
    return {**inputs, "motion/moving": moving}, truth


@pytest.mark.parametrize("bridge", [False, True])
def test_a_carried_object_seen_apart_before_the_grasp_keeps_its_own_id(bridge):
    inputs, truth = _carry_episode(bridge)
    out = _run(inputs, Params(merge=False))
    rod, hand, cup = (_ids_of(out["track/labels"], truth, o) for o in (1, 2, 3))
    assert rod == hand  # the body's pieces touch and move in every frame: one id
    assert all(c != h for c, h in zip(cup, hand))  # apart in 6 frames, so never joined, bridge or not
    assert len(set(cup)) == 1
    joined = _run(inputs, Params(merge=False, apart_frames=0))  # no such rule: carried means joined
    hand0, cup0 = (_ids_of(joined["track/labels"], truth, o) for o in (2, 3))
    assert cup0[6:] == hand0[6:] and cup0[0] != hand0[0]
    later = _run(inputs, Params(merge=False, apart_frames=7))  # apart in fewer frames than asked
    assert _ids_of(later["track/labels"], truth, 3)[6:] == _ids_of(later["track/labels"], truth, 2)[6:]


def test_pieces_that_separate_are_not_merged():
    # two objects move right together but a gap of two patches stays between them
    frames = [[(1, 2, 5, 1 + t, 4 + t), (2, 7, 10, 1 + t, 4 + t)] for t in range(6)]
    inputs, truth = _episode(frames, _features(2))
    out = _run(inputs)
    assert _ids_of(out["track/labels"], truth, 1)[0] != _ids_of(out["track/labels"], truth, 2)[0]


def test_episodes_are_tracked_apart_and_chunks_find_their_rows():
    a, _ = _episode([[(1, 2, 6, 2, 6)]] * 3, _features(1), episode=3)
    b, _ = _episode([[(1, 2, 6, 2, 6)], [(1, 2, 6, 3, 7)]], _features(1), episode=5)
    both = {k: np.concatenate([a[k], b[k]]) for k in a}
    state = fit(Params(), both)
    whole = compute(Params(), both, state)
    chunk = {k: v[2:4] for k, v in both.items()}  # the last frame of episode 3, the first of 5
    np.testing.assert_array_equal(compute(Params(), chunk, state)["track/ids"], whole["track/ids"][2:4])
    assert whole["track/ids"][:, 0].tolist() == [1, 1, 1, 1, 1]  # ids restart at 1 per episode
    missing = {**chunk, "frames/frame_index": np.array([7, 8])}
    with pytest.raises(ValueError, match="episode 3 frame 7"):
        compute(Params(), missing, state)


def test_tracked_masks_carry_cluster_ids_to_track_ids():
    clusters = np.array([[[1, 2], [0, 2]]], np.int8)
    tracks = np.array([[[4, 9], [0, 9]]], np.int16)
    masks = np.array([[[2, 2, 1], [0, 1, 1]]], np.uint8)
    np.testing.assert_array_equal(tracked_masks(masks, clusters, tracks), [[[9, 9, 4], [0, 4, 4]]])


def test_declaration_and_parameters():
    assert set(STAGE.writes) == {"track/ids", "track/labels"}
    for bad in ({"window": 0}, {"merge_min_frames": 1}, {"min_similarity": 2.0}, {"moving_threshold": 0}):
        with pytest.raises(ConfigError):
            Params(**bad)


def test_summary_counts_tracks_and_merges():
    from stages.track import summary

    feats = _features(2)
    frames = [[(1, 2, 5, 1 + t, 5 + t), (2, 5, 8, 1 + t, 4 + t)] for t in range(5)]
    inputs, _ = _episode(frames, feats)
    state = fit(Params(), inputs)
    line = summary({f"track/fit/{k}": v for k, v in state.items()})
    assert line.startswith("1 tracks over 1 episodes") and "1 merged into another" in line
