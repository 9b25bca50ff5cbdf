"""The grid search places irregular clips on their time grid first, as `refine` does
(`RefineConfig.time_grid`): searching a clip with dropped frames is searching its gridded clip,
its references following their frames."""

import numpy as np
import pytest

import skeljax
from skeljax import search, synth

AXES = {"lambda2": [1.0, 10.0]}


def _irregular():
    clean, noisy = synth.kinect_like_demo(seed=3, severity="moderate", seconds=1.5)
    clip, ref = noisy.clip.frames(slice(0, 40)), clean.frames(slice(0, 40)).positions
    keep = np.setdiff1d(np.arange(40), [7, 8, 20, 31])  # four dropped frames
    t = np.arange(40) / clip.fps
    irregular = clip.replace(positions=clip.positions[keep], states=clip.states[keep], timestamps=t[keep],
                             confidence=None, reliable=None)
    return irregular, ref[keep], keep, ref


def test_search_regrids_irregular_clips_and_their_references():
    irregular, ref, keep, full_ref = _irregular()
    grid = skeljax.to_time_grid(irregular)
    assert not grid.regular and grid.clip.n_frames == 40
    placed = np.full_like(full_ref, np.nan)
    placed[keep] = full_ref[keep]
    kw = {"criterion": "block_holdout", "strategy": "loop"}
    a = search.weight_grid([irregular], AXES, references=[ref], **kw)
    b = search.weight_grid([grid.clip], AXES, references=[placed], **kw)
    for name in ("block_holdout", "mpjpe", "bone_variance", "energy"):
        np.testing.assert_allclose(a.all_values[name], b.all_values[name], rtol=1e-12)
    # Without the time grid the 36 rows are taken as consecutive frames: another refinement.
    c = search.weight_grid([irregular], AXES, references=[ref], config=skeljax.RefineConfig().replace(time_grid=False),
                           **kw)
    assert not np.allclose(c.all_values["mpjpe"], a.all_values["mpjpe"], rtol=1e-3)


def test_a_timestamp_going_back_is_an_input_error_naming_the_frame():
    irregular, ref, _, _ = _irregular()
    t = irregular.timestamps.copy()
    t[5] = t[3]  # frame 5 before frame 4
    with pytest.raises(skeljax.InputError, match="frame 5"):
        search.weight_grid([irregular.replace(timestamps=t)], AXES, references=[ref], criterion="mpjpe")
