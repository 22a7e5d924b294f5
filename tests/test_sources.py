"""Frame sources on real files: PNG sequences, sidecars, MJPG videos, a capture that goes away."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from dozervision.errors import UserError
from dozervision.tracking.sources import (
    CameraSource,
    Frame,
    ImageSequence,
    SynthSource,
    natural_key,
    open_source,
)

W, H = 64, 48


def grey(value: int, w: int = W, h: int = H) -> np.ndarray:
    """A frame that says which one it is: uniform grey ``value`` with a marker column."""
    img = np.full((h, w), value, np.uint8)
    img[:, value % w] = 255
    return img


def write_pngs(folder: Path, names: list[str], size: tuple[int, int] = (W, H)) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, name in enumerate(names):
        p = folder / name
        assert cv2.imwrite(str(p), grey(10 + i, *size))
        paths.append(p)
    return paths


def write_video(path: Path, n: int, fps: float = 16.0) -> None:
    """An MJPG .avi (the codec that opencv-python-headless writes and reads here)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (W, H),
                             isColor=False)
    assert writer.isOpened()
    for i in range(n):
        img = np.full((H, W), 40, np.uint8)
        cv2.rectangle(img, (2 * i, 10), (2 * i + 8, 30), 220, -1)
        writer.write(img)
    writer.release()


def one_line(exc: pytest.ExceptionInfo, *needles: str) -> None:
    msg = str(exc.value)
    assert "\n" not in msg, msg
    for n in needles:
        assert n in msg, (n, msg)


def assert_good(frame: Frame, size: tuple[int, int] = (W, H)) -> None:
    assert frame.image.dtype == np.uint8 and frame.image.ndim == 2
    assert frame.image.flags.c_contiguous
    assert frame.image.shape == (size[1], size[0])


# ------------------------------------------------------------------------------------------
# image sequences
# ------------------------------------------------------------------------------------------


def test_natural_key_orders_numbers_by_value():
    names = ["frame_10.png", "frame_2.png", "Frame_1.png", "frame_1b.png", "frame_01.png"]
    # equal numbers and letters up to case: the raw string decides, so the order is fixed
    assert sorted(names, key=natural_key) == [
        "Frame_1.png", "frame_01.png", "frame_1b.png", "frame_2.png", "frame_10.png"]


def test_glob_natural_order_and_fps_times(tmp_path):
    write_pngs(tmp_path, ["frame_10.png", "frame_2.png", "frame_1.png", "frame_100.png"])
    with open_source(str(tmp_path / "frame_*.png"), fps=20.0) as src:
        assert src.size == (W, H) and src.length == 4
        frames = list(src)
    assert [f.name for f in frames] == ["frame_1.png", "frame_2.png", "frame_10.png",
                                        "frame_100.png"]
    assert [f.index for f in frames] == [0, 1, 2, 3]
    assert [f.t_s for f in frames] == pytest.approx([0, 0.05, 0.10, 0.15])
    for f in frames:
        assert_good(f)
        assert f.error is None and f.truth is None
    # file frame_1.png was written third (value 12), frame_10 first (value 10)
    assert frames[0].image[0, 0] == 12 and frames[2].image[0, 0] == 10
    assert src.frames == 4 and src.read_errors == 0 and src.end_reason == "end of source"


def test_directory_takes_image_files_only_and_default_rate(tmp_path):
    write_pngs(tmp_path, ["b.png", "a.png"])
    (tmp_path / "notes.txt").write_text("not a frame")
    (tmp_path / "sub").mkdir()
    with open_source(str(tmp_path), default_fps=8.0) as src:
        frames = list(src)
    assert [f.name for f in frames] == ["a.png", "b.png"]
    assert [f.t_s for f in frames] == pytest.approx([0, 0.125])
    assert "2 files" in src.description and "8 fps" in src.description


def test_default_rate_is_the_rigs_16_hz(tmp_path):
    write_pngs(tmp_path, ["f0.png", "f1.png"])
    with open_source(str(tmp_path / "*.png")) as src:
        assert [f.t_s for f in src] == pytest.approx([0, 1 / 16])


def test_single_image_file(tmp_path):
    (p,) = write_pngs(tmp_path, ["one.png"])
    with open_source(str(p)) as src:
        frames = list(src)
    assert len(frames) == 1 and frames[0].name == "one.png"


def test_read_ahead_depths_deliver_the_same_frames(tmp_path):
    write_pngs(tmp_path, [f"f{i}.png" for i in range(9)])
    seqs = []
    for depth in (0, 1, 2, 5, 20):
        with open_source(str(tmp_path / "*.png"), read_ahead=depth) as src:
            seqs.append([(f.index, f.name, f.image.tobytes()) for f in src])
    assert all(s == seqs[0] for s in seqs) and len(seqs[0]) == 9


def test_close_midway_stops_iteration_and_worker(tmp_path):
    write_pngs(tmp_path, [f"f{i}.png" for i in range(6)])
    src = open_source(str(tmp_path / "*.png"))
    assert next(src).index == 0
    src.close()
    assert list(src) == []
    src.close()  # idempotent
    assert not any(t.name.startswith("dozervision-readahead") and t.is_alive()
                   for t in threading.enumerate())


def test_colour_png_is_read_as_grey(tmp_path):
    rng = np.random.default_rng(3)
    colour = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "c0.png"), colour)
    cv2.imwrite(str(tmp_path / "c1.png"), colour[::-1].copy())
    with open_source(str(tmp_path / "c*.png")) as src:
        frame = next(src)
    assert_good(frame)
    ref = cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY)
    assert np.abs(frame.image.astype(int) - ref).max() <= 1


def test_mixed_sizes_name_the_odd_frame(tmp_path):
    write_pngs(tmp_path, ["f1.png", "f2.png"])
    write_pngs(tmp_path, ["f3.png"], size=(W + 2, H))
    src = open_source(str(tmp_path / "*.png"))
    assert next(src).name == "f1.png" and next(src).name == "f2.png"
    with pytest.raises(UserError) as exc:
        next(src)
    one_line(exc, "f3.png", f"{W + 2}x{H}", f"{W}x{H}", "f1.png")
    assert list(src) == []  # the source has ended


def test_empty_glob_directory_and_missing_path(tmp_path):
    with pytest.raises(UserError) as exc:
        open_source(str(tmp_path / "*.png"))
    one_line(exc, "*.png", "no image file matches")
    (tmp_path / "x.txt").write_text("x")
    with pytest.raises(UserError) as exc:
        open_source(str(tmp_path / "*"))
    one_line(exc, "1 other")
    with pytest.raises(UserError) as exc:
        open_source(str(tmp_path))
    one_line(exc, str(tmp_path), "no image files")
    with pytest.raises(UserError) as exc:
        open_source(str(tmp_path / "gone.png"))
    one_line(exc, "gone.png", "no such file")


def corrupt(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # truncated, as by a recorder killed mid-write


def test_corrupt_png_is_delivered_flagged_in_its_place(tmp_path):
    paths = write_pngs(tmp_path, [f"f{i}.png" for i in range(4)])
    corrupt(paths[2])
    warnings: list[str] = []
    with open_source(str(tmp_path / "*.png"), fps=10.0, warn=warnings.append) as src:
        frames = list(src)
    assert [f.index for f in frames] == [0, 1, 2, 3]
    assert [f.t_s for f in frames] == pytest.approx([0, 0.1, 0.2, 0.3])
    bad = frames[2]
    assert bad.error is not None and "f2.png" in bad.error
    assert_good(bad)
    assert not bad.image.any()
    assert all(f.error is None for f in (frames[0], frames[1], frames[3]))
    assert src.read_errors == 1 and src.frames == 4
    assert len(warnings) == 1 and "f2.png" in warnings[0]


def test_corrupt_png_raises_when_asked_and_first_frame_corrupt(tmp_path):
    paths = write_pngs(tmp_path, [f"f{i}.png" for i in range(3)])
    corrupt(paths[1])
    src = open_source(str(tmp_path / "*.png"), bad_frames="raise")
    next(src)
    with pytest.raises(UserError) as exc:
        next(src)
    one_line(exc, "f1.png", "cannot read image")
    # a corrupt first frame: the size comes from the next good file, the frame is flagged
    corrupt(paths[0])
    with open_source(str(tmp_path / "*.png"), warn=lambda _m: None) as src:
        assert src.size == (W, H)
        frames = list(src)
    assert [f.error is not None for f in frames] == [True, True, False]


def test_sequence_where_nothing_decodes_is_an_error(tmp_path):
    for i in range(3):
        (tmp_path / f"f{i}.png").write_bytes(b"not a png")
    with pytest.raises(UserError) as exc:
        open_source(str(tmp_path / "*.png"))
    one_line(exc, "f0.png", "no file of the sequence")


# ------------------------------------------------------------------------------------------
# timestamps sidecar
# ------------------------------------------------------------------------------------------


def sidecar_case(tmp_path: Path, text: str, n: int = 3) -> Path:
    write_pngs(tmp_path, [f"frame_{i}.png" for i in range(n)])
    (tmp_path / "timestamps.csv").write_text(text)
    return tmp_path


def test_sidecar_is_found_next_to_the_frames(tmp_path):
    sidecar_case(tmp_path, "file,t_s\nframe_0.png,100.0\nframe_1.png,100.07\n"
                 "frame_2.png,100.2\n")
    with open_source(str(tmp_path / "*.png")) as src:
        assert [f.t_s for f in src] == pytest.approx([100.0, 100.07, 100.2])
    assert "timestamps.csv" in src.description
    # an explicit --fps wins over the automatic sidecar
    with open_source(str(tmp_path / "*.png"), fps=10.0) as src:
        assert [f.t_s for f in src] == pytest.approx([0, 0.1, 0.2])


def test_explicit_sidecar_any_column_order_and_extra_rows(tmp_path):
    write_pngs(tmp_path / "frames", ["a_1.png", "a_2.png"])
    side = tmp_path / "times.csv"
    side.write_text("t_s,exposure,file\n1.5,3,a_1.png\n1.6,3,a_2.png\n1.7,3,a_3.png\n")
    warnings: list[str] = []
    with open_source(str(tmp_path / "frames"), timestamps=side, warn=warnings.append) as src:
        assert [f.t_s for f in src] == pytest.approx([1.5, 1.6])
    assert len(warnings) == 1 and "a_3.png" in warnings[0]


def test_sidecar_paths_relative_to_its_directory(tmp_path):
    write_pngs(tmp_path / "run" / "cam", ["f1.png", "f2.png"])
    side = tmp_path / "run" / "t.csv"
    side.write_text("file,t_s\ncam/f1.png,0.5\ncam/f2.png,0.6\n")
    with open_source(str(tmp_path / "run" / "cam" / "*.png"), timestamps=side) as src:
        assert [f.t_s for f in src] == pytest.approx([0.5, 0.6])


@pytest.mark.parametrize("text, needles", [
    ("file,t_s\nframe_0.png,0\nframe_2.png,0.2\n", ["timestamps.csv", "frame_1.png", "no time"]),
    ("file,t_s\nframe_0.png,0\nframe_1.png,abc\nframe_2.png,0.2\n",
     ["timestamps.csv:3", "'abc'", "frame_1.png"]),
    ("file,t_s\nframe_0.png,0\nframe_1.png,nan\nframe_2.png,0.2\n", ["timestamps.csv:3", "nan"]),
    ("file,t_s\nframe_0.png,0\nframe_1.png,0.1\nframe_2.png,0.1\n",
     ["timestamps.csv:4", "frame_2.png", "not after", "frame_1.png", "line 3"]),
    ("file,t_s\nframe_0.png,0\nframe_2.png,0.1\nframe_1.png,0.2\n",
     ["timestamps.csv:3", "frame_2.png", "not after"]),
    ("file,t_s\nframe_0.png,0\nframe_0.png,0.1\nframe_1.png,0.2\nframe_2.png,0.3\n",
     ["timestamps.csv:3", "frame_0.png", "twice", "line 2"]),
    ("name,time\nframe_0.png,0\n", ["timestamps.csv:1", "file,t_s", "name,time"]),
    ("", ["timestamps.csv:1", "found nothing"]),
    ("file,t_s\nframe_0.png\n", ["timestamps.csv:2", "expected columns"]),
])
def test_sidecar_errors_name_file_and_line(tmp_path, text, needles):
    sidecar_case(tmp_path, text)
    with pytest.raises(UserError) as exc:
        open_source(str(tmp_path / "*.png"))
    one_line(exc, *needles)


def test_sidecar_option_errors(tmp_path):
    sidecar_case(tmp_path, "file,t_s\n")
    with pytest.raises(UserError) as exc:
        open_source(str(tmp_path / "*.png"), timestamps=tmp_path / "nope.csv")
    one_line(exc, "nope.csv", "no such")
    with pytest.raises(UserError) as exc:
        open_source(str(tmp_path / "*.png"), timestamps=tmp_path / "timestamps.csv", fps=16)
    one_line(exc, "not both")
    with pytest.raises(UserError) as exc:
        open_source("0", timestamps=tmp_path / "timestamps.csv")
    one_line(exc, "image sequences only")


@pytest.mark.parametrize("fps", [0, -16, float("nan"), float("inf")])
def test_bad_rate(tmp_path, fps):
    write_pngs(tmp_path, ["f.png"])
    with pytest.raises(UserError) as exc:
        open_source(str(tmp_path / "*.png"), fps=fps)
    one_line(exc, "--fps", "positive")


def test_realtime_replay_of_a_sequence_is_paced(tmp_path):
    write_pngs(tmp_path, [f"f{i}.png" for i in range(6)])
    t0 = time.monotonic()
    with open_source(str(tmp_path / "*.png"), fps=20.0, realtime=True) as src:
        n = len(list(src))
    elapsed = time.monotonic() - t0
    assert n == 6 and elapsed >= 0.9 * 5 / 20


# ------------------------------------------------------------------------------------------
# video files
# ------------------------------------------------------------------------------------------


def test_video_file_frames_and_times(tmp_path):
    path = tmp_path / "pass3.avi"
    write_video(path, 20, fps=16.0)
    with open_source(str(path)) as src:
        assert src.size == (W, H) and src.length == 20
        frames = list(src)
    assert len(frames) == 20 and src.end_reason == "end of file"
    assert [f.index for f in frames] == list(range(20))
    t = np.array([f.t_s for f in frames])
    assert np.all(np.diff(t) > 0)
    assert t == pytest.approx(np.arange(20) / 16.0, abs=2e-3)
    for f in frames:
        assert_good(f)
    assert frames[3].name == "pass3.avi:3"
    # the moving bar: frame i is bright at column 2 i + 4
    assert frames[5].image[20, 14] > 150 and frames[5].image[20, 30] < 100
    # --fps replaces the file's times
    with open_source(str(path), fps=10.0) as src:
        assert [f.t_s for f in src][:3] == pytest.approx([0, 0.1, 0.2])


def test_video_missing_or_corrupt_is_one_clean_error(tmp_path, capfd):
    with pytest.raises(UserError) as exc:
        open_source(str(tmp_path / "pass9.mp4"))
    one_line(exc, "pass9.mp4", "no such file")
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"this is not a video" * 100)
    capfd.readouterr()
    with pytest.raises(UserError) as exc:
        open_source(str(bad))
    one_line(exc, "broken.mp4", "cannot read as a video")
    assert capfd.readouterr().err == ""  # FFmpeg's own complaint is folded into the message


def test_unknown_forms_are_listed(tmp_path):
    for spec in ["", "nonsense", str(tmp_path / "x.doc")]:
        with pytest.raises(UserError) as exc:
            open_source(spec)
        one_line(exc, "camera index", "video file", "image glob", "synth")
    other = tmp_path / "notes.doc"
    other.write_text("hello")
    with pytest.raises(UserError) as exc:
        open_source(str(other))
    one_line(exc, "notes.doc", "not a frame source")


# ------------------------------------------------------------------------------------------
# cameras: back-off and reopen, driven by real captures of a file
# ------------------------------------------------------------------------------------------


def test_camera_that_cannot_be_opened_is_an_error(capfd):
    capfd.readouterr()
    if Path("/dev/video63").exists():
        pytest.skip("a real /dev/video63 exists")
    with pytest.raises(UserError) as exc:
        open_source("63")
    one_line(exc, "camera 63", "cannot open")
    assert capfd.readouterr().err == ""


class FlakyOpener:
    """Opens the video file as a 'camera'; attempts listed in ``missing`` open a missing file.

    The capture ends when the file ends, which is what a camera that stops delivering looks
    like to the source; the calls' times show the back-off.
    """

    def __init__(self, video: Path, missing: set[int]) -> None:
        self.video, self.missing = video, missing
        self.calls: list[float] = []

    def __call__(self) -> cv2.VideoCapture:
        self.calls.append(time.monotonic())
        k = len(self.calls) - 1
        target = self.video.with_name("absent.avi") if k in self.missing else self.video
        return cv2.VideoCapture(str(target))


def test_camera_back_off_doubles_and_frames_continue(tmp_path):
    video = tmp_path / "cam.avi"
    write_video(video, 3)
    opener = FlakyOpener(video, missing={1, 2, 3, 4, 5})
    warnings: list[str] = []
    src = CameraSource(opener, "cam7", reopen_timeout_s=10.0, backoff_start_s=0.05,
                       backoff_max_s=0.4, warn=warnings.append)
    frames = [next(src) for _ in range(6)]
    src.close()
    assert [f.index for f in frames] == list(range(6))
    assert [f.name for f in frames[:2]] == ["cam7:0", "cam7:1"]
    for f in frames:
        assert_good(f)
    # opens: 0 initial, 1-5 a missing file, 6 the file again; waits before them 0.05, 0.1,
    # 0.2, 0.4, 0.4 (capped), 0.4 s: each at least that long (a loaded machine waits longer)
    waits = np.diff(opener.calls[1:])
    assert len(opener.calls) == 7
    for got, want in zip(waits, [0.1, 0.2, 0.4, 0.4, 0.4], strict=True):
        assert got >= want * 0.95, (waits, want)
    t = [f.t_s for f in frames]
    assert np.all(np.diff(t) > 0)
    assert t[3] - t[2] >= 0.95 * (0.05 + 0.1 + 0.2 + 0.4 * 3)  # the outage shows in t_s
    assert src.reopens == 6 and src.read_errors == 1
    (gap,) = src.gaps
    assert gap.after_frame == 2 and gap.attempts == 6 and gap.end_s is not None
    assert t[2] <= gap.start_s < gap.end_s <= t[3]
    assert gap.duration_s == pytest.approx(gap.end_s - gap.start_s)
    assert len(warnings) == 2 and "reopening" in warnings[0] and "again" in warnings[1]
    assert not src.failed


def test_camera_gives_up_after_timeout_without_raising(tmp_path):
    video = tmp_path / "cam.avi"
    write_video(video, 2)
    opener = FlakyOpener(video, missing=set(range(1, 1000)))
    warnings: list[str] = []
    src = CameraSource(opener, "cam0", reopen_timeout_s=1.0, warn=warnings.append)
    assert (src.backoff_start_s, src.backoff_max_s) == (0.1, 2.0)  # the defaults
    t0 = time.monotonic()
    frames = list(src)
    elapsed = time.monotonic() - t0
    assert len(frames) == 2
    assert elapsed >= 1.0  # it kept trying until the deadline
    assert src.failed and "giving up" in (src.end_reason or "")
    assert warnings[-1] == src.end_reason
    # attempts at 0.1, 0.3, 0.7 and the last one at the deadline (fewer if the machine is slow,
    # never more: the waits double)
    assert 2 <= src.reopens <= 5
    assert src.gaps[0].end_s is None


def test_camera_file_that_disappears_and_reappears(tmp_path):
    """The capture's file is moved away when the outage starts and back 0.5 s later."""
    video = tmp_path / "cam.avi"
    aside = tmp_path / "aside.avi"
    write_video(video, 4)
    restore: list[threading.Timer] = []

    def on_warning(message: str) -> None:
        if "reopening" in message:
            video.rename(aside)
            restore.append(threading.Timer(0.5, aside.rename, args=(video,)))
            restore[-1].start()

    src = CameraSource(lambda: cv2.VideoCapture(str(video)), "cam1", reopen_timeout_s=10.0,
                       warn=on_warning)
    with src:
        frames = [next(src) for _ in range(8)]
    restore[0].join()
    assert [f.index for f in frames] == list(range(8))
    gap = src.gaps[0]
    assert gap.after_frame == 3 and gap.duration_s is not None
    assert gap.duration_s >= 0.5  # the file was away for 0.5 s
    assert gap.attempts >= 2  # at 0.1, 0.3, 0.7 (and 1.5) s after the failure


# ------------------------------------------------------------------------------------------
# synthetic rig
# ------------------------------------------------------------------------------------------


def fake_path(n: int, fps: float, loops: int = 1):
    """A real iterator of (state, image) like live_frames yields, for the source's logic."""
    for _ in range(loops):
        for k in range(n):
            state = SimpleNamespace(frame=k, t_s=k / fps, x_c_mm=float(k))
            yield state, np.full((H, W, 3), k, np.uint8)


def test_synth_source_loops_keep_time_increasing():
    src = SynthSource(fake_path(4, 16.0, loops=3), "path", fps=16.0, realtime=False)
    frames = list(src)
    assert len(frames) == 12
    t = np.array([f.t_s for f in frames])
    assert np.diff(t) == pytest.approx(np.full(11, 1 / 16))
    assert frames[5].truth.frame == 1 and frames[5].name == "synth:path:1"
    assert_good(frames[0])


def test_synth_source_realtime_pacing():
    t0 = time.monotonic()
    with SynthSource(fake_path(9, 20.0), "path", fps=20.0, realtime=True) as src:
        n = len(list(src))
    paced = time.monotonic() - t0
    assert n == 9 and paced >= 0.9 * 8 / 20
    with SynthSource(fake_path(9, 20.0), "path", fps=20.0, realtime=False) as src:
        fast = list(src)
    assert [f.t_s for f in fast] == pytest.approx([k / 20.0 for k in range(9)])



@pytest.mark.slow
def test_synth_rig_frames_with_truth_in_real_time():
    # setting the scene up takes seconds; after that frames come at the scene's rate
    with open_source("synth", fps=16.0) as src:  # real time by default
        assert "real time" in src.description
        t0 = time.monotonic()
        frames = [next(src) for _ in range(6)]
        paced = time.monotonic() - t0
    assert paced >= 0.9 * 5 / 16
    assert [f.index for f in frames] == list(range(6))
    assert np.diff([f.t_s for f in frames]) == pytest.approx(np.full(5, 1 / 16))
    for f in frames:
        assert_good(f, src.size)
        assert f.truth is not None and f.truth.t_s == pytest.approx(f.t_s)
    assert src.size == (640, 480)
    assert frames[2].name == f"synth:path:{frames[2].truth.frame}"


def test_synth_unknown_scene_is_a_user_error():
    with pytest.raises(UserError) as exc:
        open_source("synth:nowhere")
    one_line(exc, "synth:nowhere", "unknown", "path")


def test_image_sequence_class_directly(tmp_path):
    paths = write_pngs(tmp_path, ["x1.png", "x2.png"])
    src = ImageSequence(paths, times=[3.0, 4.0], read_ahead=1)
    assert [(f.name, f.t_s) for f in src] == [("x1.png", 3.0), ("x2.png", 4.0)]
