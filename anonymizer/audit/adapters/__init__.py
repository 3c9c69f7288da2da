"""Model adapters of the audit: describers (frames -> description) and judges (two descriptions -> %).

Importing this package loads no model client; each adapter imports its client when built.
"""

from anonymizer.audit.adapters.base import (
    AdapterError,
    AnswerTooLargeError,
    Describer,
    JpegFrame,
    Judge,
    Judgement,
    TransientAdapterError,
    encode_jpeg,
)
from anonymizer.audit.adapters.calls import CallPolicy, ReliableDescriber, ReliableJudge, ResponseCache
from anonymizer.audit.adapters.fake import FunctionDescriber, FunctionJudge, MotionDescriber, OverlapJudge
from anonymizer.audit.adapters.registry import DESCRIBER_GROUP, JUDGE_GROUP, available, load_describer, load_judge

__all__ = [
    "AdapterError",
    "AnswerTooLargeError",
    "CallPolicy",
    "DESCRIBER_GROUP",
    "Describer",
    "FunctionDescriber",
    "FunctionJudge",
    "JUDGE_GROUP",
    "JpegFrame",
    "Judge",
    "Judgement",
    "MotionDescriber",
    "OverlapJudge",
    "ReliableDescriber",
    "ReliableJudge",
    "ResponseCache",
    "TransientAdapterError",
    "available",
    "encode_jpeg",
    "load_describer",
    "load_judge",
]
