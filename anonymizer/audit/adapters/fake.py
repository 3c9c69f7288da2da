"""Deterministic adapters shipped in the library, for tests and dry runs (no model, no network).

- :class:`MotionDescriber` (``fake-motion``) describes where a video moves, from frame
  differences alone: whether the figure travels across the view, and whether the upper or lower
  part of the moving region moves most, on which side. Same frames, same words.
- :class:`OverlapJudge` (``fake-overlap``) scores two descriptions by the share of content words
  they have in common (Jaccard index, in percent).
- :class:`FunctionDescriber` and :class:`FunctionJudge` wrap a function, so a test can script
  exact answers or failures.

They stand in for a vision-language model and a judge model: their figures show that the audit
runs end to end, never how well a release preserves actions.
"""

from __future__ import annotations

import re
from typing import Callable, Sequence

import numpy as np

from anonymizer.audit.adapters.base import JpegFrame, Judgement, decode_jpeg

_MOTION_LEVELS = 12.0  # 8-bit luma change that counts as motion
_TRAVEL = 0.08  # share of the frame width the moving region must travel to count as moving across
_STOP_WORDS = frozenset(
    "a an and are as at be by for from has have in is it its of on or the their then to with while this that".split()
)


class MotionDescriber:
    """Describes a video's motion from frame differences (a stand-in for a vision-language model)."""

    name = "fake-motion"
    stand_in = True  # no model: a report that used it can never pass (anonymizer.audit.report)

    def __init__(self, config=None):
        # Never the configured model's name: "fake-motion/Qwen/Qwen2.5-VL-7B-Instruct" passed a
        # dry run off as a real describer's.
        self.model = "frame-differences-v1"

    def describe(self, frames: Sequence[JpegFrame], prompt: str) -> str:
        images = [decode_jpeg(f).astype(np.float64) for f in frames]
        if len(images) < 2:
            return "The figure holds one position; no movement can be seen in a single frame."
        gray = [0.2126 * i[..., 0] + 0.7152 * i[..., 1] + 0.0722 * i[..., 2] for i in images]
        masks = [np.abs(b - a) > _MOTION_LEVELS for a, b in zip(gray, gray[1:])]
        union = np.logical_or.reduce(masks)
        if union.sum() < 0.0005 * union.size:
            return "The figure stands still; arms, legs and head hardly move."
        height, width = union.shape
        rows, cols = np.nonzero(union)
        y0, y1 = np.percentile(rows, [2, 98])
        x0, x1 = np.percentile(cols, [2, 98])
        centroids = [np.nonzero(m)[1].mean() / width for m in masks if m.any()]
        travel = centroids[-1] - centroids[0] if len(centroids) > 1 else 0.0
        upper = lower = left = right = 0.0
        y_mid, x_mid = (y0 + y1) / 2, (x0 + x1) / 2
        for m in masks:
            r, c = np.nonzero(m)
            upper += float((r < y_mid).sum())
            lower += float((r >= y_mid).sum())
            top = r < y_mid
            left += float((c[top] < x_mid).sum())
            right += float((c[top] >= x_mid).sum())
        sentences = []
        if abs(travel) > _TRAVEL:
            direction = "right" if travel > 0 else "left"
            sentences.append(f"The figure walks across the view towards the {direction}, stepping forward with alternating legs.")
            sentences.append("The legs swing forward and back in turn while the arms swing gently at the sides.")
        else:
            sentences.append("The figure stays in place, standing upright and facing forward.")
            if upper > 1.5 * lower:
                side = "left" if left > 1.5 * right else "right" if right > 1.5 * left else None
                if side:
                    sentences.append(f"One arm, on the image's {side} side, is raised and moves repeatedly back and forth, as in a wave.")
                else:
                    sentences.append("Both arms move in front of the body while the legs stay still.")
                sentences.append("The legs stay planted; the head turns slightly.")
            elif lower > 1.5 * upper:
                sentences.append("The legs move while the arms stay close to the body.")
            else:
                sentences.append("Arms and legs both move while the figure keeps its place.")
        return " ".join(sentences)


def content_words(text: str) -> set[str]:
    return {w for w in re.findall(r"[a-z]+", text.lower()) if len(w) > 2 and w not in _STOP_WORDS}


class OverlapJudge:
    """Similarity of two descriptions as the Jaccard index of their content words, in percent."""

    name = "fake-overlap"
    stand_in = True

    def __init__(self, config=None):
        self.model = "jaccard-words-v1"

    def judge(self, first: str, second: str, prompt: str) -> Judgement:
        a, b = content_words(first), content_words(second)
        if not a and not b:
            return Judgement(100.0, "both descriptions are empty")
        shared = len(a & b)
        union = len(a | b)
        return Judgement(100.0 * shared / union, f"{shared} of {union} content words shared")


class FunctionDescriber:
    """A describer whose answers come from ``fn(frames, prompt)``."""

    stand_in = True  # a test double: its answers measure nothing

    def __init__(self, fn: Callable[[Sequence[JpegFrame], str], str], name: str = "function", model: str = "function"):
        self.fn = fn
        self.name = name
        self.model = model

    def describe(self, frames: Sequence[JpegFrame], prompt: str) -> str:
        return self.fn(frames, prompt)


class FunctionJudge:
    """A judge whose answers come from ``fn(first, second, prompt)``."""

    stand_in = True

    def __init__(self, fn: Callable[[str, str, str], Judgement], name: str = "function", model: str = "function"):
        self.fn = fn
        self.name = name
        self.model = model

    def judge(self, first: str, second: str, prompt: str) -> Judgement:
        return self.fn(first, second, prompt)
