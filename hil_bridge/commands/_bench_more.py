"""The benchmarks of the tuner and the bridge (registered under `hil-tune bench`)."""

from __future__ import annotations

import argparse


def register(bsub, common) -> None:
    del bsub, common  # filled in as the tuner and bridge benchmarks land
