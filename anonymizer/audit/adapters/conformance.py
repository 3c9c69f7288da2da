"""Conformance tests every describer and judge must pass, shipped so a lab's adapter can reuse them.

Subclass in a pytest module and provide the factory::

    class TestMyDescriber(DescriberConformance):
        def make_describer(self):
            return MyDescriber(AdapterConfig(adapter="my-vlm", base_url="http://127.0.0.1:8000/v1"))

pytest collects the inherited ``test_*`` methods. Nothing here reaches the network: an HTTP
adapter's subclass points it at a server on 127.0.0.1.
"""

from __future__ import annotations

import numpy as np

from anonymizer.audit.adapters.base import Describer, Judge, Judgement, encode_jpeg
from anonymizer.audit.adapters.calls import CallPolicy, ReliableDescriber, ReliableJudge, ResponseCache

PROMPT = "Describe the actions of the human."
JUDGE_PROMPT = "Compare the two descriptions and give a percentage of similarity."
WAVE = "The figure stands in place and raises the right arm, waving the hand side to side."
WAVE_AGAIN = "Standing in place, the figure lifts its right arm and waves the hand from side to side."
WALK = "The person walks across the room from left to right with long steps, arms swinging."


def moving_block_frames(count: int = 4, size: tuple[int, int] = (96, 128)) -> list[bytes]:
    """JPEG frames of a dark block moving right over a light background."""
    frames = []
    for i in range(count):
        image = np.full(size + (3,), 230, dtype=np.uint8)
        x = 10 + 20 * i
        image[30:70, x : x + 20] = (60, 80, 140)
        frames.append(encode_jpeg(image, 512))
    return frames


class DescriberConformance:
    """What every describer does."""

    def make_describer(self) -> Describer:
        raise NotImplementedError

    def test_implements_the_interface(self):
        describer = self.make_describer()
        assert isinstance(describer, Describer)
        assert isinstance(describer.name, str) and describer.name
        assert isinstance(describer.model, str) and describer.model

    def test_describes_frames_in_text(self):
        text = self.make_describer().describe(moving_block_frames(), PROMPT)
        assert isinstance(text, str) and text.strip()

    def test_behind_the_cache_a_repeat_costs_no_call(self, tmp_path):
        reliable = ReliableDescriber(self.make_describer(), CallPolicy(retries=0), ResponseCache(tmp_path / "cache"))
        frames = moving_block_frames()
        first = reliable.describe(frames, PROMPT)
        assert reliable.calls == 1
        assert reliable.describe(frames, PROMPT) == first
        assert reliable.calls == 1
        reliable.describe(frames, PROMPT, repeat=1)
        assert reliable.calls == 2  # a repeat is a new description, not a cache hit


class JudgeConformance:
    """What every judge does."""

    def make_judge(self) -> Judge:
        raise NotImplementedError

    def test_implements_the_interface(self):
        judge = self.make_judge()
        assert isinstance(judge, Judge)
        assert isinstance(judge.name, str) and judge.name
        assert isinstance(judge.model, str) and judge.model

    def test_answers_a_percentage_and_a_rationale(self):
        result = self.make_judge().judge(WAVE, WAVE_AGAIN, JUDGE_PROMPT)
        assert isinstance(result, Judgement)
        assert 0.0 <= result.similarity_pct <= 100.0
        assert isinstance(result.rationale, str)

    def test_paired_descriptions_score_above_unrelated_ones(self):
        judge = self.make_judge()
        paired = judge.judge(WAVE, WAVE_AGAIN, JUDGE_PROMPT).similarity_pct
        unrelated = judge.judge(WAVE, WALK, JUDGE_PROMPT).similarity_pct
        assert paired > unrelated

    def test_behind_the_cache_a_repeat_costs_no_call(self, tmp_path):
        reliable = ReliableJudge(self.make_judge(), CallPolicy(retries=0), ResponseCache(tmp_path / "cache"))
        first = reliable.judge(WAVE, WALK, JUDGE_PROMPT)
        again = reliable.judge(WAVE, WALK, JUDGE_PROMPT)
        assert reliable.calls == 1
        assert again == first
