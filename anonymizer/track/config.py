"""Configuration of the tracker and of subject roles."""

from __future__ import annotations


from pydantic import BaseModel, ConfigDict, Field, model_validator


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class RolesConfig(_Frozen):
    """How tracks get roles (see :mod:`anonymizer.track.roles`). The roster and the per-clip
    override files are the steward's private inputs of a run (``--roster``, ``--overrides-dir``):
    their content, never their path, joins the fit's key."""

    adult_min_age_years: float = Field(16.0, gt=0, description="apparent age from which a track is proposed as an adult")
    adult_min_height_m: float = Field(1.55, gt=0, description="without an age, standing height from which a track is proposed as an adult")
    roster_age_tolerance_years: float = Field(2.0, ge=0, description="a roster subject matches a track whose apparent age is this close")
    roster_height_tolerance_m: float = Field(0.12, ge=0, description="and whose height is this close to the measured one")


class TrackThresholds(_Frozen):
    """The four thresholds a confirmed child's search lowers (see :class:`TrackConfig`)."""

    min_score: float = Field(ge=0, le=1, description="detections below are ignored")
    high_score: float = Field(ge=0, le=1, description="detections from this score take part in the first association")
    birth_score: float = Field(ge=0, le=1, description="an unmatched detection from this score starts a track")
    flag_keypoint_confidence: float = Field(ge=0, le=1, description="confidence a keypoint needs to count (body support, flags)")

    @model_validator(mode="after")
    def _ordered_thresholds(self) -> "TrackThresholds":
        if not self.min_score <= self.high_score:
            raise ValueError("min_score must not exceed high_score")
        return self


class ConfirmedChildTracking(TrackThresholds):
    """The tracker's thresholds in a session whose steward confirms a child in it
    (:func:`anonymizer.track.roles.confirms_child`): a small, lying or dimly lit child scores
    low, and a track of them is worth starting on less. Where the plain thresholds are lower
    already, they stay."""

    min_score: float = Field(0.1, ge=0, le=1, description="detections below are ignored")
    high_score: float = Field(0.35, ge=0, le=1, description="detections from this score take part in the first association")
    birth_score: float = Field(0.4, ge=0, le=1, description="an unmatched detection from this score starts a track")
    flag_keypoint_confidence: float = Field(0.3, ge=0, le=1, description="confidence a keypoint needs to count (body support, flags)")


class TrackConfig(_Frozen):
    """ByteTrack-style association on boxes and keypoints with a Kalman motion model.

    Each frame, live tracks are predicted by a constant-velocity Kalman filter on the box (centre,
    aspect, height). Detections at least ``high_score`` are matched first, to confirmed and lost
    tracks, on ``1 - (iou_weight * IoU + (1 - iou_weight) * OKS)``; detections between
    ``min_score`` and ``high_score`` then to the confirmed tracks still unmatched; the rest to
    tentative tracks. An unmatched detection of at least ``birth_score`` starts a tentative track,
    confirmed after ``birth_frames`` frames in a row. A track unseen for more than
    ``max_gap_frames`` ends; until then it can be re-associated, the filter bridging the gap.
    After the clip, fragments whose motion joins up are merged.

    A confirmed child's search (:meth:`for_confirmed_child`) lowers the thresholds and keeps the
    plain ones in ``plain_thresholds``: the clip is then tracked with the plain thresholds
    first, and the lower ones only add to that (see :mod:`anonymizer.track.clip`), so weak
    detections neither steal a person's matches nor flag them as overlapped.
    """

    min_score: float = Field(0.2, ge=0, le=1, description="detections below are ignored")
    high_score: float = Field(0.5, ge=0, le=1, description="detections from this score take part in the first association")
    birth_score: float = Field(0.6, ge=0, le=1, description="an unmatched detection from this score starts a track")
    birth_frames: int = Field(2, ge=1, description="frames in a row before a new track is confirmed")
    birth_max_iou: float = Field(0.65, gt=0, le=1, description="no track is born from a detection overlapping one already taken this much (duplicates, joined-up poses)")
    iou_weight: float = Field(0.5, ge=0, le=1, description="share of IoU in the match similarity; the rest is OKS")
    max_cost: float = Field(0.8, gt=0, le=1, description="first association: matches costlier than this are refused")
    low_max_cost: float = Field(0.5, gt=0, le=1, description="second (low-score) association's limit")
    tentative_max_cost: float = Field(0.7, gt=0, le=1, description="limit for matches to tentative tracks")
    max_shift: float = Field(1.0, gt=0, description="a match moving the box centre by more box heights than this is refused")
    max_gap_frames: int = Field(30, ge=0, description="a track unseen for longer ends")
    min_track_frames: int = Field(3, ge=1, description="shorter tracks are reported as fragments and not fitted")
    merge_max_gap_frames: int = Field(75, ge=0, description="fragments this far apart in time may be merged")
    merge_max_distance: float = Field(0.6, ge=0, description="... when the later starts within this many box heights of where the earlier was heading")
    merge_max_size_ratio: float = Field(1.35, ge=1, description="... and their box heights differ by at most this factor")
    flag_min_keypoints: int = Field(6, ge=0, le=23, description="an observation with fewer confident keypoints is flagged")
    flag_keypoint_confidence: float = Field(0.5, ge=0, le=1, description="confidence a keypoint needs to count")
    flag_overlap_iou: float = Field(0.4, gt=0, le=1, description="an observation overlapping another person this much is flagged")
    roles: RolesConfig = RolesConfig()
    confirmed_child: ConfirmedChildTracking = Field(
        default_factory=ConfirmedChildTracking, description="lower thresholds for a session the steward's roster confirms a child in"
    )
    plain_thresholds: TrackThresholds | None = Field(
        None,
        description="set by for_confirmed_child: the thresholds the clip is tracked with first; the lower ones only add people and frames that run missed",
    )

    @model_validator(mode="after")
    def _ordered_thresholds(self) -> "TrackConfig":
        if not self.min_score <= self.high_score:
            raise ValueError("min_score must not exceed high_score")
        return self

    def for_confirmed_child(self) -> "TrackConfig":
        """This config with the lower of its own and ``confirmed_child``'s thresholds, its own
        kept as ``plain_thresholds`` (those of the first search, when called again)."""
        names = TrackThresholds.model_fields
        plain = self.plain_thresholds or TrackThresholds.model_validate({name: getattr(self, name) for name in names})
        lowered = {name: min(getattr(self, name), getattr(self.confirmed_child, name)) for name in names}
        return TrackConfig.model_validate({**self.model_dump(), **lowered, "plain_thresholds": plain.model_dump()})

    def plain(self) -> "TrackConfig":
        """The config of the plain search: this one with ``plain_thresholds`` restored (itself
        when it has none)."""
        if self.plain_thresholds is None:
            return self
        return TrackConfig.model_validate({**self.model_dump(), **self.plain_thresholds.model_dump(), "plain_thresholds": None})
