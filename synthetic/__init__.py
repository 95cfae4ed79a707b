"""Seeded synthetic ground truth and estimator-like observations, for tests and benchmarks without pixels.

- `synthetic.motion`: procedural signing-like SMPL-X motion (`generate_sequence`, `generate_corpus`,
  `corpus_video`), deterministic per (seed, video id);
- `synthetic.clearance`: the arm correction that keeps every sequence's hands out of the head, torso and other
  hand on the body model's mesh;
- `synthetic.observations`: what the estimators would say about it (`observe` -> keypoints, detections, body,
  hands tables, and optionally faces) and the ground truth as a `smoothed` table (`ground_truth_table`).

The synthetic backends (operators/backends/synthetic.py) regenerate a video from `[synthetic]` in the config and
its id, so a manifest of `synthetic://<video_id>?frames=N&width=W&height=H&fps=F` URIs (`video_uri`) runs the
whole workflow on the ground truth of `corpus_video(seed, video_id, ...)`.
"""
from __future__ import annotations

from .motion import (
    FAIL_VIDEO_MARKER, CorpusSettings, Signer, SyntheticSequence, corpus_settings, corpus_video, corpus_video_ids,
    generate_corpus, generate_sequence, make_lexicon, make_signer, video_uri,
)

__all__ = [
    "FAIL_VIDEO_MARKER", "CorpusSettings", "Signer", "SyntheticSequence", "corpus_video", "corpus_video_ids",
    "generate_corpus", "generate_sequence", "make_lexicon", "make_signer", "corpus_settings", "video_uri",
]
