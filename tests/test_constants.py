"""Each shared constant has one source; where a copy remains, it agrees with the source."""

from __future__ import annotations

from xvo.cli import build_parser
from xvo.constants import RHO, TAU_U
from xvo.data.audio import DEFAULT_AUDIO_LEN
from xvo.layout import AUDIO_RATE
from xvo.model.config import AudioDecoderConfig, LossConfig


def test_loss_defaults_are_the_papers():
    assert LossConfig().rho == RHO
    assert AudioDecoderConfig().length == DEFAULT_AUDIO_LEN == AUDIO_RATE // 10


def test_label_help_shows_the_threshold_in_use():
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    text = " ".join(sub.choices["label"].format_help().split())  # argparse wraps at the terminal's width
    assert f"default {TAU_U} nats" in text


def test_synth_writes_at_the_layout_rate():
    from xvo.synth import audio

    assert audio.RATE == AUDIO_RATE
