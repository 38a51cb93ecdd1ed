"""The AR section's like-with-like TRE: the measured RMS TRE over repeated acquisitions vs Fitzpatrick's RMS TRE.

Eq. 2.22 predicts sqrt(<TRE^2>) over registrations; `twin_workflow.repeat_registration` (what the demo's
registration table and figure show) measures the same RMS over K acquisitions of the same pipeline.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from endoar.experiments import twin_workflow as tw

#: shorter dwells than the demo's (0.6 s rest, 0.4 s move): half the EM stream, the same dwell detection
FAST = {"dwell_s": 0.6, "move_s": 0.4}


@pytest.fixture(scope="module")
def anatomy():
    from endoar.twin.scene import load_scene_anatomy

    return load_scene_anatomy("nasal", 0)  # the demo's phantom (seed 0)


def test_invariant_measured_rms_tre_matches_the_prediction(anatomy):
    res = tw.repeat_registration(anatomy, np.asarray(tw.STYLUS_TIP_MM), n_trials=12, seed=0, **FAST)
    assert res.tre_mm.shape == (12, len(anatomy.structures)) and res.n_trials == 12
    # isotropic 0.5 mm touch error plus averaged EM noise, the true tip: the prediction holds per target
    # (12 trials: the measured RMS scatters by ~12 %)
    assert np.all((res.ratio > 0.6) & (res.ratio < 1.5)), res.ratio
    # one registration's TRE scatters far more than the RMS over 12 (a single draw of the distribution)
    spread = res.tre_mm / res.tre_rms_predicted_mm
    assert spread.max() / spread.min() > 3.0
    # the pooled FLE estimate recovers the touch error (0.5 mm RMS 3-D) plus a little EM noise
    assert 0.4 < res.fle_pooled_mm < 0.7
    d = json.loads(json.dumps(res.to_dict()))
    assert d["n_trials"] == 12 and set(d["tre_rms_measured_by_target_mm"]) == set(anatomy.structures)


def test_feature_a_pointer_tip_bias_breaks_the_prediction(anatomy):
    # a pivot-calibration error of ~1 mm moves every fiducial alike: the FRE absorbs it, the targets
    # inherit it, so the measured RMS TRE exceeds what the FRE-based prediction says
    tip = np.asarray(tw.STYLUS_TIP_MM) + [0.5, 0.3, 0.8]
    res = tw.repeat_registration(anatomy, tip, n_trials=6, seed=0, **FAST)
    assert res.ratio.max() > 1.6, res.ratio


def test_feature_the_first_trial_is_the_single_registration(anatomy):
    one = tw.register_phantom(anatomy, np.asarray(tw.STYLUS_TIP_MM), seed=5, **FAST)
    res = tw.repeat_registration(anatomy, np.asarray(tw.STYLUS_TIP_MM), n_trials=2, seed=5, **FAST)
    np.testing.assert_allclose(res.tre_mm[0], one.report.tre_mm)
    np.testing.assert_allclose(res.predicted_by_trial_mm[0], one.report.predicted_tre_mm)
    assert res.seeds == (5, 6)
    with pytest.raises(ValueError, match="n_trials"):
        tw.repeat_registration(anatomy, np.asarray(tw.STYLUS_TIP_MM), n_trials=1)
