"""Blinded video ids and seeded randomness: ids are HMAC-SHA256 of a stimulus's content keyed
with the plan's seed (stable when other segments or conditions are added), and every random
choice draws from a ``random.Random`` seeded the same way.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import random


def _digest(seed: int, text: str) -> bytes:
    return hmac.new(str(seed).encode("ascii"), text.encode("utf-8"), hashlib.sha256).digest()


def blinded_id(seed: int, text: str) -> str:
    """12 lowercase base32 characters (60 bits) of HMAC-SHA256(seed, text): unguessable without
    the seed, reproducible with it."""
    return base64.b32encode(_digest(seed, text)).decode("ascii")[:12].lower()


def rng(seed: int, purpose: str) -> random.Random:
    """A ``random.Random`` for one purpose, seeded from the plan seed (independent streams)."""
    return random.Random(int.from_bytes(_digest(seed, "rng|" + purpose)[:8], "big"))


def _segment_text(seg) -> str:
    """A :class:`plan.Segment`'s content as text (its audio, capture and times)."""
    return f"{seg.audio.name}|{seg.start_s:.3f}|{seg.end_s:.3f}"
