"""xvo ingest: timestamp subsampling, audio, rotation, VFR, bad files, resume, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from xvo.cli import main
from xvo.data.ingest import IngestOptions, ingest_many, ingest_video, sequence_names
from xvo.data.sampling import TickSelector, select_nearest
from xvo.errors import InputError
from xvo.layout import read_audio, read_image, read_sequence


def test_acceptance_dashcam_clip(tmp_path, dashcam):
    """The real dashcam clip at 10 fps: 89 +- 1 frames, 8.84 s stereo 44.1 kHz audio, meta says so."""
    src = dashcam
    assert main(["ingest", str(src), "--out", str(tmp_path), "--fps", "10", "--quiet"]) == 0
    info = read_sequence(tmp_path, "solidWhiteRight")
    assert abs(info.num_frames - 89) <= 1
    audio, rate = read_audio(info.paths.audio)
    assert rate == 44100 and audio.shape[1] == 2
    assert audio.shape[0] / rate == pytest.approx(8.84, abs=1e-3)
    meta = json.loads(info.paths.meta.read_text())
    assert meta["frames"] == info.num_frames and meta["audio"] is True
    assert meta["duration"] == pytest.approx(8.84, abs=1e-3) and meta["audio_duration"] == pytest.approx(8.84, abs=1e-3)
    assert meta["audio_rate"] == 44100 and meta["audio_channels"] == 2
    assert meta["source_resolution"] == [960, 540] and meta["resolution"] == [640, 360]
    assert read_image(info.frame_path(0)).shape == (360, 640, 3)
    # ticks every 0.1 s, nearest frame: times stay within half a source frame of their tick
    ticks = np.arange(info.num_frames) / 10
    assert np.abs(info.times - ticks).max() <= 0.02 + 1e-9


@pytest.mark.parametrize("times,rate,expected", [
    ([0.0, 0.1, 0.2, 0.3], 10, [0, 1, 2, 3]),  # same rate keeps everything
    ([0.0, 0.033, 0.067, 0.1, 0.133, 0.167, 0.2], 10, [0, 3, 6]),
    ([0.0, 0.2, 0.4], 10, [0, 1, 2]),  # slower source: no duplicates
    ([5.0, 5.04, 5.09, 5.2], 10, [0, 2, 3]),  # origin is the first frame
    ([0.0, 0.04, 0.04, 0.12], 10, [0, 3]),  # repeated timestamp ignored
])
def test_select_nearest(times, rate, expected):
    assert select_nearest(times, rate) == expected


def test_tick_selector_rejects_bad_rate():
    with pytest.raises(ValueError):
        TickSelector(0)


@pytest.mark.parametrize("channels", [1, 2])
def test_audio_mono_duplicated_stereo_kept(tmp_path, make_video, channels):
    src = make_video(tmp_path / "clip.mp4", n=20, fps=20, audio_channels=channels)
    r = ingest_video(src, tmp_path / "out", options=IngestOptions(fps=10))
    assert r.status == "done" and r.frames == 10
    audio, rate = read_audio(tmp_path / "out/sequences/clip/audio.wav")
    assert rate == 44100 and audio.shape == (round(r.duration * 44100), 2)
    if channels == 1:
        np.testing.assert_array_equal(audio[:, 0], audio[:, 1])
    # a 440 Hz tone survives the resampling (amplitude ~0.5 in the middle of the clip)
    mid = audio[audio.shape[0] // 4 : 3 * audio.shape[0] // 4, 0]
    assert 0.4 < np.abs(mid).max() < 0.6
    spec = np.abs(np.fft.rfft(mid))
    assert np.fft.rfftfreq(mid.size, 1 / rate)[spec.argmax()] == pytest.approx(440, abs=5)


def test_no_audio_track_means_no_audio_file(tmp_path, make_video):
    src = make_video(tmp_path / "silent.mp4", n=10, fps=10)
    ingest_video(src, tmp_path / "out")
    info = read_sequence(tmp_path / "out", "silent")
    assert not info.has_audio and not info.paths.audio.exists()
    assert info.meta["audio"] is False and info.meta["audio_rate"] is None


def test_variable_frame_rate_uses_timestamps(tmp_path, make_video):
    times = [0.0, 0.03, 0.05, 0.2, 0.21, 0.33, 0.5, 0.52]
    src = make_video(tmp_path / "vfr.mkv", times=times)
    ingest_video(src, tmp_path / "out")
    info = read_sequence(tmp_path / "out", "vfr")
    np.testing.assert_allclose(info.times, [0.0, 0.05, 0.2, 0.33, 0.5], atol=1e-6)
    # frame content follows the chosen source frames (grey level 10 * source index + 20)
    levels = [int(np.median(read_image(info.frame_path(i))[:, 10:])) for i in range(info.num_frames)]
    assert levels == pytest.approx([20, 40, 50, 70, 80], abs=4)


@pytest.mark.parametrize("rotation,shape", [(90, (64, 48)), (-90, (64, 48)), (180, (48, 64)), (0, (48, 64))])
def test_rotation_metadata_applied(tmp_path, make_video, rotation, shape):
    src = make_video(tmp_path / "rot.mp4", n=5, fps=10, size=(64, 48), rotation=rotation)
    r = ingest_video(src, tmp_path / "out")
    img = read_image(tmp_path / "out/sequences/rot/image_2/000000.jpg")
    assert img.shape[:2] == shape
    assert r.meta["rotation"] == rotation % 360
    assert r.meta["resolution"] == [shape[1], shape[0]]
    # the white bar on the left edge of the coded picture ends up where the rotation puts it
    bar = {0: img[:, :3], 90: img[-3:, :], 180: img[:, -3:], 270: img[:3, :]}[rotation % 360]
    assert bar.mean() > 200


def test_max_side_resizes_never_enlarges(tmp_path, make_video):
    src = make_video(tmp_path / "big.mp4", n=3, fps=10, size=(160, 90))
    r = ingest_video(src, tmp_path / "a", options=IngestOptions(max_side=80))
    assert r.meta["resolution"] == [80, 45]
    r = ingest_video(src, tmp_path / "b", options=IngestOptions(max_side=1000))
    assert r.meta["resolution"] == [160, 90]


def test_corrupt_video_clear_error_nothing_left(tmp_path):
    bad = tmp_path / "garbage.mp4"
    bad.write_bytes(b"\x00not a video at all" * 100)
    with pytest.raises(InputError, match=r"garbage\.mp4: cannot open video"):
        ingest_video(bad, tmp_path / "out")
    assert not (tmp_path / "out/sequences/garbage").exists()
    assert not (tmp_path / "out/.ingest-tmp").exists()


def test_truncated_video_clear_error_nothing_left(tmp_path, make_video):
    src = make_video(tmp_path / "full.mkv", n=100, fps=25, size=(64, 48))
    data = src.read_bytes()
    cut = tmp_path / "cut.mkv"
    cut.write_bytes(data[: len(data) // 3])  # Matroska declares its duration up front
    with pytest.raises(InputError, match=r"cut\.mkv: (truncated|corrupt)"):
        ingest_video(cut, tmp_path / "out")
    assert not (tmp_path / "out/sequences/cut").exists()
    assert not (tmp_path / "out/.ingest-tmp").exists()


def test_video_cut_short_is_kept_with_a_warning(tmp_path, make_video, capsys):
    """The bug: a video cut to 95 % of its bytes ingested "successfully" with no word that its
    last frames were missing (within the truncation tolerance, so usable)."""
    src = make_video(tmp_path / "full.mkv", n=100, fps=25, size=(64, 48))
    data = src.read_bytes()
    cut = tmp_path / "cut.mkv"
    cut.write_bytes(data[: int(len(data) * 0.95)])
    assert main(["ingest", str(cut), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "warning: " in err and "cut.mkv: the video ends" in err and "before its declared duration" in err, err
    meta = json.loads((tmp_path / "out/sequences/cut/meta.json").read_text())
    assert 0.08 < meta["ended_early_s"] < 1.0 and meta["frames"] < 40
    assert main(["ingest", str(src), "--out", str(tmp_path / "out2"), "--quiet"]) == 0
    assert "warning" not in capsys.readouterr().err  # a whole file: no warning
    assert json.loads((tmp_path / "out2/sequences/full/meta.json").read_text())["ended_early_s"] == 0.0


def test_truncated_real_clip(tmp_path, dashcam):
    src = dashcam
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(src.read_bytes()[:300_000])
    with pytest.raises(InputError, match=r"truncated video: decoded [0-9.]+ s of the declared 8.84 s"):
        ingest_video(cut, tmp_path / "out")
    assert not (tmp_path / "out/sequences").exists() or not any((tmp_path / "out/sequences").iterdir())


def test_many_resumable_parallel_and_failures_isolated(tmp_path, make_video, capsys):
    vids = tmp_path / "videos"
    (vids / "a").mkdir(parents=True)
    (vids / "b").mkdir()
    make_video(vids / "a" / "drive.mp4", n=10, fps=10)
    make_video(vids / "b" / "drive.mp4", n=12, fps=10)  # same stem: disambiguated names
    make_video(vids / "other clip.mkv", n=8, fps=10)
    (vids / "broken.mp4").write_bytes(b"junk")
    (vids / "notes.txt").write_text("not a video")
    out = tmp_path / "out"
    rc = main(["ingest", str(vids), "--out", str(out), "--workers", "2", "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "broken.mp4: cannot open video" in err and "Traceback" not in err
    seqs = sorted(p.name for p in (out / "sequences").iterdir())
    assert len(seqs) == 3 and "other_clip" in seqs
    assert sum(s.startswith("drive-") for s in seqs) == 2
    stamp = {s: (out / "sequences" / s / "meta.json").stat().st_mtime_ns for s in seqs}
    results = ingest_many([vids / "a", vids / "b", vids / "other clip.mkv"], out, progress=False)
    assert [r.status for r in results] == ["skipped"] * 3
    assert stamp == {s: (out / "sequences" / s / "meta.json").stat().st_mtime_ns for s in seqs}


def test_resume_after_interrupted_run_discards_partial(tmp_path, make_video):
    src = make_video(tmp_path / "v.mp4", n=10, fps=10)
    out = tmp_path / "out"
    # a killed run leaves a scratch folder and possibly an incomplete sequence without meta.json
    (out / ".ingest-tmp" / "v.abc").mkdir(parents=True)
    (out / "sequences" / "v" / "image_2").mkdir(parents=True)
    r = ingest_video(src, out)
    assert r.status == "done" and read_sequence(out, "v").num_frames == 10


def test_name_clash_with_other_source_is_an_error(tmp_path, make_video):
    (tmp_path / "x").mkdir()
    (tmp_path / "y").mkdir()
    a = make_video(tmp_path / "x" / "v.mp4", n=5, fps=10)
    b = make_video(tmp_path / "y" / "v.mp4", n=5, fps=10)
    ingest_video(a, tmp_path / "out")
    with pytest.raises(InputError, match="already exists from another source"):
        ingest_video(b, tmp_path / "out")


def test_sequence_names_sanitised_and_unique(tmp_path):
    names = sequence_names([tmp_path / "a b#c.mp4", tmp_path / "x/dup.mp4", tmp_path / "y/dup.mp4"])
    assert names[0] == "a_b_c"
    assert names[1] != names[2] and all(n.startswith("dup-") for n in names[1:])


def test_cli_missing_input(tmp_path, capsys):
    assert main(["ingest", str(tmp_path / "nope.mp4"), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "nope.mp4: no such video file or folder" in capsys.readouterr().err


def test_audio_only_file_is_clear(tmp_path):
    from fractions import Fraction

    import av

    path = tmp_path / "song.m4a"
    with av.open(str(path), "w", format="mp4") as c:
        a = c.add_stream("aac", rate=44100, layout="stereo")
        for s0 in range(0, 44100, 1024):
            f = av.AudioFrame.from_ndarray(np.zeros((2, 1024), np.float32), format="fltp", layout="stereo")
            f.sample_rate, f.pts, f.time_base = 44100, s0, Fraction(1, 44100)
            for p in a.encode(f):
                c.mux(p)
        for p in a.encode():
            c.mux(p)
    with pytest.raises(InputError, match=r"song\.m4a: no video stream"):
        ingest_video(path, tmp_path / "out")


def test_cli_max_side_zero_keeps_size_and_no_audio_flag(tmp_path, make_video):
    src = make_video(tmp_path / "c.mp4", n=6, fps=10, size=(96, 64), audio_channels=2)
    assert main(["ingest", str(src), "--out", str(tmp_path / "o"), "--max-side", "0", "--no-audio", "--quiet"]) == 0
    info = read_sequence(tmp_path / "o", "c")
    assert info.meta["resolution"] == [96, 64] and not info.has_audio and info.meta["audio"] is False
    assert main(["ingest", str(src), "--out", str(tmp_path / "o"), "--fps", "0"]) == 2


@pytest.mark.parametrize("kw, message", [
    (dict(fps=0), "fps must be a positive number, got 0"),
    (dict(fps=float("nan")), "fps must be a positive number"),
    (dict(max_side=-1), "max_side must be >= 0"),
    (dict(jpeg_quality=0), "jpeg_quality must be in 1..100"),
])
def test_library_errors_name_the_parameters(kw, message):
    """A Python caller is told about IngestOptions' fields, not about the CLI's flags."""
    with pytest.raises(InputError, match=message) as e:
        IngestOptions(**kw)
    assert "--" not in str(e.value)


def test_cli_errors_name_the_flags(tmp_path, capsys):
    assert main(["ingest", str(tmp_path), "--out", str(tmp_path / "o"), "--fps", "0", "--quiet"]) == 2
    assert "--fps must be positive, got 0" in capsys.readouterr().err


def test_audio_on_the_video_clock(tmp_path, make_video):
    """A tone starting at 0.5 s starts at sample 22050 of audio.wav (encoder delay compensated)."""
    src = make_video(tmp_path / "onset.mp4", n=20, fps=20, audio_channels=2, onset=0.5)
    ingest_video(src, tmp_path / "out")
    audio, rate = read_audio(tmp_path / "out/sequences/onset/audio.wav")
    env = np.abs(audio[:, 0])
    start = int(np.argmax(env > 0.1))
    assert abs(start / rate - 0.5) < 0.005
    assert env[: int(0.45 * rate)].max() < 0.05


@pytest.mark.parametrize("ext", ["mp4", "mkv"])
def test_garbage_in_the_middle_is_clear(tmp_path, make_video, ext):
    src = make_video(tmp_path / f"ok.{ext}", n=60, fps=25, audio_channels=2)
    data = bytearray(src.read_bytes())
    n = len(data)
    data[n // 3 : n // 3 + n // 4] = np.random.default_rng(0).integers(0, 256, n // 4, dtype=np.uint8).tobytes()
    bad = tmp_path / f"bad.{ext}"
    bad.write_bytes(bytes(data))
    with pytest.raises(InputError, match=rf"bad\.{ext}: (corrupt video|truncated video)"):
        ingest_video(bad, tmp_path / "out")
    assert not (tmp_path / "out/sequences/bad").exists()


def test_regression_scratch_parent_removed_by_a_finishing_worker(tmp_path, make_video, monkeypatch):
    """Bug: with ``--workers 2`` a worker that finished removed the empty ``.ingest-tmp`` between
    another worker's ``mkdir`` and ``mkdtemp``, which then failed ("<name>.part: No such file or
    directory") and lost that video. The scratch folder is now made again with its parent."""
    import tempfile

    from xvo.data import ingest as ingest_mod

    make_video(tmp_path / "clip.mp4", n=6, fps=10)
    real_mkdtemp, calls = tempfile.mkdtemp, []

    def mkdtemp_after_the_other_worker(*args, dir=None, **kwargs):
        calls.append(dir)
        if len(calls) == 1:
            Path(dir).rmdir()  # the other worker's cleanup wins the race once
        return real_mkdtemp(*args, dir=dir, **kwargs)

    monkeypatch.setattr(ingest_mod.tempfile, "mkdtemp", mkdtemp_after_the_other_worker)
    res = ingest_video(tmp_path / "clip.mp4", tmp_path / "out")
    assert res.status == "done" and res.frames == 6 and len(calls) == 2
    assert (tmp_path / "out/sequences/clip/meta.json").is_file()
    assert not (tmp_path / "out/.ingest-tmp").exists()


@pytest.mark.parametrize(("onset", "silent"), [(None, False), (1e9, True)])
def test_digitally_silent_audio_is_marked_and_gives_no_audio_label(tmp_path, make_video, onset, silent):
    """A camera that recorded no sound writes a track of zeros: meta.json says so, the sequence
    reads as having no audio, and the dataset's audio label is invalid; a real tone is kept."""
    from xvo.data import SequenceDataset
    from xvo.data.ingest import SILENT_PEAK

    src = make_video(tmp_path / "clip.mp4", n=20, fps=10, audio_channels=2, onset=onset)
    meta = ingest_video(src, tmp_path / "out", options=IngestOptions(fps=10)).meta
    assert meta["audio"] is True and (tmp_path / "out" / "sequences" / "clip" / "audio.wav").is_file()
    assert meta["audio_silent"] is silent
    assert (meta["audio_peak"] < SILENT_PEAK) is silent and (silent or meta["audio_peak"] > 0.3)  # the tone's 0.5
    info = read_sequence(tmp_path / "out", "clip")
    assert info.has_audio is not silent
    item = SequenceDataset(tmp_path / "out", size=(32, 48), audio_len=441)[3]
    assert bool(item["audio_valid"]) is not silent


def test_real_dashcam_clips_without_sound_are_found_silent(tmp_path, shared_data):
    """Of the real dashcam clips, solidWhiteRight's track is zeros and vankata11's stays under
    -90 dBFS; erinflee's has road noise (peak about 0.3)."""
    folder = shared_data / "real" / "dashcam"
    clips = {"solidWhiteRight": True, "vankata11__road": True, "erinflee__road": False}
    missing = [c for c in clips if not (folder / f"{c}.mp4").is_file()]
    if missing:
        pytest.skip(f"real dashcam clips not found: {missing}")
    for clip, silent in clips.items():
        meta = ingest_video(folder / f"{clip}.mp4", tmp_path, options=IngestOptions(fps=2, max_side=64)).meta
        assert meta["audio_silent"] is silent, (clip, meta["audio_peak"])
