"""Exports of simulated or imported gaits for other tools (USD animation for DCC applications)."""

from .usd_animation import GaitRecorder, GaitRecording, write_gait_usd

__all__ = ["GaitRecorder", "GaitRecording", "write_gait_usd"]
