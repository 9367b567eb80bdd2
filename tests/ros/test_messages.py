"""Typestores and the digests that guard the fast decoders."""

from __future__ import annotations

from abhm_cli.ros import STANDARD_DIGESTS, typestore


def test_standard_digests_match_rosbags() -> None:
    """The fast decoders are used only for these definitions: they must be the standard ones."""
    for ros1, digests in STANDARD_DIGESTS.items():
        store = typestore("ros1_noetic" if ros1 else "ros2_humble")  # Noetic's with the tf types added
        for msgtype, digest in digests.items():
            computed = store.generate_msgdef(msgtype)[1] if ros1 else store.hash_rihs01(msgtype)
            assert computed == digest, msgtype
