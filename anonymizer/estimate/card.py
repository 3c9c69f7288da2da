"""The estimator's model card, written from its sidecar: data, metrics, limits, licence."""

from __future__ import annotations

from pathlib import Path

from anonymizer.estimate.augment import MAPPED_SHARE, RESIDUAL_SHARE
from anonymizer.estimate.model import WINDOW_CORRELATION
from anonymizer.estimate.synthetic import AGE_MIXTURE

CARD_NAME = "MODEL_CARD.md"

_GROUP_YEARS = {"infant": "0-1.5", "toddler": "1.5-4", "child": "4-13", "teen": "13-18", "adult": "18-80"}


def _detector_section(meta: dict) -> str:
    """What the detector map did, or that there was none."""
    m = meta.get("detector_map")
    if not m:
        return "\nKeypoints at anny's own joints: no detector map (its points are not any detector's).\n"
    return f"""
**The real detector in the loop.** A detector does not mark anny's joints (BlazePose's ears sit on
the head's surface, inside anny's COCO ears, and an infant's head then reads narrower, hence
older). {m['frames']} frames of other synthetic subjects were rendered (skin, hair, clothes, a wall or
a mat behind, random light and exposure) and run through {m['detector']}; it found the person in
{m['frames_found']}. A linear map from anny's points to the detector's, in the body's own upright frame,
fitted on those pairs (robust, left/right symmetric), moves the points of {MAPPED_SHARE:.0%} of the training
windows to where the detector marks them before the noise: held-out offset {m['held_out_rms_identity_mean']:.4f}
body sizes with anny's points, {m['held_out_rms_mapped_mean']:.4f} mapped (`detector-map-mediapipe.json`, made
by `anonymizer estimator train --redetect 1500`). What the map leaves is the detector's own error,
which is not independent jitter (a lying infant's arms go wrong together, confidences fall in
patterns): {_residual_share(meta)} of the mapped windows take one real frame's residuals (all points and
confidences, from a subject in the same posture; {meta.get('detector_residual_frames') or 0} frames,
`detector-residuals-mediapipe.npz`) in place of the drawn noise. Other detectors have other
definitions: fine-tune (`anonymizer estimator finetune`) on fits made with them.
"""


def _age_mixture() -> str:
    """The training ages as the card states them: '28 % under 2, 18 % 2-6, ...'."""
    total = sum(w for w, _, _ in AGE_MIXTURE)
    parts = [f"{w / total:.0%} {'under ' + format(hi, 'g') if lo == 0 else format(lo, 'g') + '-' + format(hi, 'g')}" for w, lo, hi in AGE_MIXTURE]
    return ", ".join(parts).replace("%", " %")


def _residual_share(meta: dict) -> str:
    return f"{RESIDUAL_SHARE:.0%}" if meta.get("detector_residual_frames") else "none"


def render_card(meta: dict) -> str:
    """Markdown model card of the weights ``meta`` (the sidecar JSON) describes."""
    config = meta["train_config"]
    rows = "\n".join(
        f"| {group} ({_GROUP_YEARS.get(group, '?')} y) | {m['subjects']} | {m['height_abs_err_pct']:.1f} | {m['height_abs_err_pct_sd']:.1f} "
        f"| {m['height_abs_err_pct_worst']:.1f} | {m['age_mae_years']:.1f} | {m['height_within_2sd']:.2f} |"
        for group, m in sorted(meta["metrics_synthetic_val"].items(), key=lambda item: list(_GROUP_YEARS).index(item[0]))
    )
    calibration = ", ".join(f"{t} x{c:.2f}" for t, c in zip(meta["shape_targets"], meta["sd_calibration"]))
    return f"""# AionHMR-b-kp: size and age from 2D keypoints

A small network ({meta['hidden']} units wide, three encoder layers, shape and pose heads) that
reads one person's 2D keypoints (COCO-17 and six foot points, with confidences; one frame or a
window of four) and predicts anny's phenotype (age, standing height, gender, muscle, weight,
proportions), each with a calibrated SD, plus a global orientation and body pose per frame to
start the fit. Under 2 ms per person on one CPU core (`benchmarks/estimator.py`).

- **Weights:** `aionhmr-b-kp.safetensors`, SHA-256 `{meta['weights_sha256']}`; the sidecar
  `aionhmr-b-kp.json` holds the digest, target scaling and calibration. Loading refuses a file
  that does not match them.
- **Made by:** `python -m anonymizer.estimate.train --out anonymizer/estimate/data` (or
  `anonymizer estimator train`), seeded (seed {config['seed']}), CPU only; training code digest
  `{meta['training_code_sha256'][:16]}...`.

## Training data

Generated, none collected: {config['subjects']} anny subjects x {config['windows_per_subject']}
windows of {config['frames']} frames. Ages 0-80 years ({_age_mixture()}), both sexes, heights
drawn around the WHO growth references (z ~ N(0, 1.2), clipped at +-3 SD), muscle, weight and
proportions varied. Postures real footage has: lying supine and prone, swaddled, held upright,
crawling, sitting on the floor and on a chair, standing, walking, reaching, squatting, kneeling,
jumping, chosen by age. Cameras of 40-90 degrees field of view, 1.5-7 m away, from 10 degrees below
to straight above (lying subjects), with roll. Detector-like noise drawn anew every batch: jitter
growing towards the limbs' ends, outliers, left/right swaps of limbs or of the whole body,
occluded parts, truncation at the frame's edge, missing foot points, windows of 1-4 frames.
{_detector_section(meta)}
## Metrics

Held-out synthetic subjects ({config['val_subjects']}, another seed), with detector-like noise:

| group | subjects | mean abs height error % | SD | worst | age MAE (years) | true height within +-2 SD |
|---|---|---|---|---|---|---|
{rows}

SD calibration on the held-out set (factor on the network's own SD): {calibration}.
These are one window's readings. A track's windows are pooled as evidence: each window's reading
is the training population's prior times what it showed, and the track's reading multiplies what
they showed, counting W windows as W / (1 + (W - 1) x {WINDOW_CORRELATION:g}) independent ones, so a long track
reads nearer its truth than any one window (the prior's pull towards childhood, which every
window of an adult has, is not kept W times) with an SD that still covers it
(`benchmarks/estimator.py` measures 40-frame tracks). The fit's own figures (the estimate as start and prior, real detections of rendered clips) are in
`benchmarks/fit_accuracy.py`; real images and videos in `benchmarks/real_images.py`.

## Limits

- Trained on anny bodies only. Real people differ from anny's proportions, clothing hides
  joints, and a real detector errs in its own ways: the real-footage check is small (a handful of
  people), so treat the SD as a guide, and give a roster, a measured height or a calibrated camera
  where one exists (each outranks the estimate).
- Past about six years the keypoints hardly tell age: under a detector's noise an older child and
  an adult have the same keypoint proportions. On held-out synthetic windows every age from 6 to
  80 reads as 12-15 years, and a network trained only to tell adults from 6-17-year-olds reaches
  70 % on exact keypoints but chance (49 % against 52 %) under the detector's map and noise
  (`benchmarks/age_identifiability.py`). Adult ages come with a wide SD; give adults a role and
  children a roster age.
- Adult size is the weak point with MediaPipe's keypoints: about 18 % mean height error from one
  frame of rendered subjects, and the two real adults checked (`benchmarks/real_images.py`) read
  child-sized. The weights before the detector map read adults better, but only on anny's own
  keypoints, which no detector gives.
- Trained for MediaPipe's keypoint definition: on a detector that marks joints as anny does, adults
  read about a quarter short. Fine-tune (`anonymizer estimator finetune`) on fits made with it.
- Keypoints alone cannot tell size from distance; the estimate reads proportions, which carry
  age, and age carries height only within the population's spread.
- The pose and orientation are coarse: a start for the fit, tried only where they fit better.

## Licence

Weights: Apache-2.0, like the code. Trained only on generated anny bodies (anny: Apache-2.0 code,
CC0 assets); no image or person went into training. Weights fine-tuned on a steward's archive
(`anonymizer estimator finetune`) are learnt from that archive's keypoints: keep them private.
"""


def write_card(meta: dict, folder: Path) -> Path:
    path = folder / CARD_NAME
    path.write_text(render_card(meta), encoding="utf-8")
    return path
