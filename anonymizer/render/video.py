"""Browser-playable H.264 MP4 writing and streaming reads, with nothing but the picture inside.

The writer makes MP4 files that carry one H.264 (yuv420p, BT.709, limited range) video stream and
nothing else: no audio, no creation time, no encoder tag (``fflags=+bitexact``) and no x264
version/options SEI (removed from the bitstream with the ``filter_units`` bitstream filter).
x264 runs with a fixed thread count and without macroblock-tree rate control: measured here,
the x264 build PyAV ships reads uninitialised memory in mbtree (valgrind shows it), which made
about one encode in ten of the same frames differ, even single-threaded. Without it the same
frames give the same bytes, at a few percent more bitrate.
"""

from __future__ import annotations

import logging
from fractions import Fraction
from pathlib import Path
from typing import Iterator

import av
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from anonymizer.core.errors import AnonymizerError
from anonymizer.core.hashing import sha256_file

logger = logging.getLogger(__name__)

_SEI_NAL_TYPE = 6


class VideoError(AnonymizerError):
    """A video cannot be written or read."""

    def __init__(self, file: str | Path, problem: str):
        self.file = str(file)
        self.problem = problem
        super().__init__(f"{self.file}: {problem}")


def _frame_rate(fps: float) -> Fraction:
    """fps as an exact fraction (25 -> 25/1, 29.97 -> 2997/100, 30000/1001 kept)."""
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    return Fraction(fps).limit_denominator(1001)


class H264Writer:
    """Write RGB frames, one by one, into an H.264 MP4.

    Odd widths and heights are padded to even (yuv420p needs it) by repeating the last column or
    row; readers then see the padded size (:attr:`encoded_width`, :attr:`encoded_height`).

    Args:
        path: output ``.mp4`` file (overwritten).
        width, height: size of the frames :meth:`write` receives, pixels.
        fps: frames per second.
        crf: x264 constant rate factor, 0 (lossless) to 51.
        preset: x264 speed preset.
        threads: x264 threads; fixed rather than automatic because the bytes depend on it.
    """

    def __init__(
        self,
        path: str | Path,
        width: int,
        height: int,
        fps: float,
        *,
        crf: int = 18,
        preset: str = "medium",
        threads: int = 1,
    ):
        if width <= 0 or height <= 0:
            raise ValueError(f"frame size must be positive, got {width}x{height}")
        self.path = Path(path)
        self.width, self.height = int(width), int(height)
        self.encoded_width = self.width + self.width % 2
        self.encoded_height = self.height + self.height % 2
        self.rate = _frame_rate(fps)
        self.frames_written = 0
        self.sha256: str | None = None
        try:
            self._container = av.open(str(self.path), mode="w", format="mp4", options={"fflags": "+bitexact"})
            stream = self._container.add_stream(
                "libx264",
                rate=self.rate,
                options={
                    "crf": str(crf),
                    "preset": preset,
                    "threads": str(threads),
                    "x264-params": "mbtree=0",
                },
            )
        except (av.FFmpegError, OSError) as exc:
            raise VideoError(self.path, f"cannot open for writing ({exc})") from exc
        stream.width, stream.height = self.encoded_width, self.encoded_height
        stream.pix_fmt = "yuv420p"
        context = stream.codec_context
        context.time_base = 1 / self.rate
        context.flags |= av.codec.context.Flags.bitexact
        context.colorspace = 1  # AVCOL_SPC_BT709
        context.color_primaries = 1  # AVCOL_PRI_BT709
        context.color_trc = 1  # AVCOL_TRC_BT709
        context.color_range = 1  # AVCOL_RANGE_MPEG (limited)
        self._stream = stream
        self._sei_filter: av.bitstream.BitStreamFilterContext | None = None
        self._closed = False

    def _mux(self, packet: av.Packet | None) -> None:
        if self._sei_filter is None:
            # Created at the first packet: the filter copies the opened encoder's parameters.
            self._sei_filter = av.bitstream.BitStreamFilterContext(
                f"filter_units=remove_types={_SEI_NAL_TYPE}", self._stream
            )
        for filtered in self._sei_filter.filter(packet):
            filtered.stream = self._stream
            self._container.mux(filtered)

    def write(self, frame_rgb: np.ndarray) -> None:
        """Encode one frame: (height, width, 3) uint8 RGB."""
        if self._closed:
            raise VideoError(self.path, "write after close")
        frame_rgb = np.asarray(frame_rgb)
        if frame_rgb.dtype != np.uint8 or frame_rgb.shape != (self.height, self.width, 3):
            raise VideoError(
                self.path,
                f"frame {self.frames_written} is {frame_rgb.dtype} {frame_rgb.shape}, "
                f"expected uint8 {(self.height, self.width, 3)}",
            )
        pad_y, pad_x = self.encoded_height - self.height, self.encoded_width - self.width
        if pad_y or pad_x:
            frame_rgb = np.pad(frame_rgb, ((0, pad_y), (0, pad_x), (0, 0)), mode="edge")
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame_rgb), format="rgb24")
        frame = frame.reformat(
            format="yuv420p",
            src_colorspace="ITU709",
            dst_colorspace="ITU709",
            dst_color_range="MPEG",
            threads=1,
        )
        frame.pts = self.frames_written
        frame.time_base = 1 / self.rate
        for packet in self._stream.encode(frame):
            self._mux(packet)
        self.frames_written += 1

    def close(self) -> None:
        """Flush the encoder, finish the file and record its SHA-256 (idempotent).

        With no frame written, no file is left and :attr:`sha256` stays None.
        """
        if self._closed:
            return
        self._closed = True
        try:
            if self.frames_written:
                for packet in self._stream.encode(None):
                    self._mux(packet)
                self._mux(None)
        finally:
            self._container.close()
        if not self.frames_written:
            self.path.unlink(missing_ok=True)
            logger.warning("no frame was written to %s; no file left", self.path.name)
            return
        self.sha256 = sha256_file(self.path)
        logger.debug("wrote %d frames to %s", self.frames_written, self.path.name)

    def __enter__(self) -> "H264Writer":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def _open_for_reading(path: str | Path):
    """(container, its first video stream); the caller closes the container.

    Raises:
        VideoError: the file cannot be opened, or holds no video stream.
    """
    try:
        container = av.open(str(path))
    except (av.FFmpegError, OSError) as exc:
        raise VideoError(path, f"cannot open for reading ({exc})") from exc
    if not container.streams.video:
        container.close()
        raise VideoError(path, "no video stream")
    return container, container.streams.video[0]


def read_video_frames(path: str | Path) -> Iterator[np.ndarray]:
    """Decode a video's first video stream frame by frame: (H, W, 3) uint8 RGB each."""
    container, stream = _open_for_reading(path)
    with container:
        stream.thread_type = "AUTO"
        for frame in container.decode(stream):
            yield frame.to_ndarray(format="rgb24")


class VideoInfo(BaseModel):
    """What a video file holds, as read back by PyAV (for tests and the audit)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    format_name: str
    codec: str
    pix_fmt: str | None
    width: int
    height: int
    fps: float
    n_frames: int = Field(description="frames decoded")
    n_audio_streams: int
    n_other_streams: int = Field(description="streams that are neither the first video nor audio")
    container_tags: dict[str, str]
    stream_tags: dict[str, str]


def probe_video(path: str | Path) -> VideoInfo:
    """Decode the whole file once and describe it."""
    container, stream = _open_for_reading(path)
    with container:
        n_frames = sum(1 for _ in container.decode(stream))
        return VideoInfo(
            format_name=container.format.name,
            codec=stream.codec_context.name,
            pix_fmt=stream.codec_context.pix_fmt,
            width=stream.codec_context.width,
            height=stream.codec_context.height,
            fps=float(stream.average_rate or stream.base_rate or 0),
            n_frames=n_frames,
            n_audio_streams=len(container.streams.audio),
            n_other_streams=len(container.streams) - 1 - len(container.streams.audio),
            container_tags=dict(container.metadata),
            stream_tags=dict(stream.metadata),
        )
