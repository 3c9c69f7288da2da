"""AionHMR-b-kp: a small learned estimator of size, age, orientation and pose from 2D keypoints.

From keypoints alone size and distance trade off, so the fit cannot tell a near infant from a far
adult by reprojection; proportions can (an infant's head is about a quarter of its length, an
adult's an eighth). The estimator reads them: per person, from the 2D keypoints of one frame or a
short window, it predicts anny's phenotype (age, height and the rest) with an uncertainty, plus the
global orientation and body pose a fit can start from. It is trained on anny bodies we generate
(:mod:`anonymizer.estimate.synthetic`), and can be fine-tuned on a steward's own fits, as the
AionHMR paper trains AionHMR-b on AionHMR-a's pseudo ground truth.

- :mod:`~anonymizer.estimate.features`: keypoints -> scale-free network input.
- :mod:`~anonymizer.estimate.network`: the network (pure torch module).
- :mod:`~anonymizer.estimate.synthetic`: training subjects, postures and cameras.
- :mod:`~anonymizer.estimate.augment`: detector-like noise, occlusion and truncation.
- :mod:`~anonymizer.estimate.train`: the reproducible training command.
- :mod:`~anonymizer.estimate.model`: loading the shipped (or a fine-tuned) weights and estimating.
"""
