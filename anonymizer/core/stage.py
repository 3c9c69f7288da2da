"""The contract between the runner and its stages.

A stage declares itself with a :class:`Stage`: its name, the typed reader of its output (a
:class:`StageOutput` subclass, the only code that knows that output's file names), the outputs
it reads, what else a unit of it needs (the source, the secret, the clip's cues) and what its
progress counts. The runner (:mod:`anonymizer.pipeline.runner`) walks an ordered list of these
declarations; it knows no stage by name.

One unit of work is a :class:`Unit`: a stage on one clip (or, for a run-level stage, on the whole
run). Its units open what they read through :meth:`Unit.input`, never by a file name of another
stage.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, ClassVar, TypeVar

from pydantic import BaseModel

from anonymizer.core.errors import StageError

O = TypeVar("O", bound="StageOutput")
RUN_UNIT = "run"  # the unit id of a run-level stage's one unit (its manifest's ``unit``)


class StageOutput:
    """A sealed output of one stage, read through its methods (``FitOutput(folder).tracks()``).

    Subclasses set :attr:`stage` and own the output's file names: their writers are what the
    stage's unit writes with, and what a test builds an upstream output with.
    """

    stage: ClassVar[str]

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)

    @classmethod
    def open(cls: type[O], folder: str | Path) -> O:
        return cls(folder)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.folder)!r})"


Opener = Callable[[type[O]], O]  # stage output type -> that output of the unit's clip


@dataclass(frozen=True)
class Unit:
    """Everything one unit needs. The source path and secret live only in memory: they are
    never written into the unit's output, its manifest or its key."""

    stage: str
    key: str
    clip_id: str
    code_version: str
    config: BaseModel
    pipeline: BaseModel
    store_root: Path
    inputs: dict[str, str]  # stage -> key of the outputs read, e.g. "fit"; "shapes" for render and package
    source: Path | None = field(default=None, repr=False)
    secret: bytes | None = field(default=None, repr=False)
    cues: BaseModel | None = field(default=None, repr=False)  # the clip's cues, for a stage that takes them (the fit)

    def input_dir(self, stage: str) -> Path:
        return self.store_root / stage / self.inputs[stage]

    def input(self, output: type[O]) -> O:
        """The sealed output of ``output.stage`` this unit was keyed on, opened by its reader."""
        if output.stage not in self.inputs:
            raise StageError(self.stage, self.clip_id, f"no {output.stage} input: the runner gives it to the stages that read it")
        return output.open(self.input_dir(output.stage))


def _one(_: Opener) -> int:
    return 1


@dataclass(frozen=True)
class Stage:
    """What a stage declares to the runner.

    ``progress_total`` is how many items (``progress_unit``) one unit will report, from the
    outputs it reads. A ``per_run`` stage has one unit over every clip still live (the released
    shapes: k-anonymity clusters across clips); ``clip_part`` then names what of its output one
    clip's later units depend on, and they hash that, not its key, so a clip whose part did not
    change is not redone when another clip changes.
    """

    name: str
    output: type[StageOutput]
    reads: tuple[type[StageOutput], ...] = ()
    reads_source: bool = False
    needs_secret: bool = False
    takes_cues: bool = False
    progress_unit: str = "frames"
    progress_total: Callable[[Opener], int] = _one
    per_run: bool = False
    clip_part: Callable[[Any, str], str] | None = None

    def reads_stage(self, name: str) -> bool:
        return any(o.stage == name for o in self.reads)
