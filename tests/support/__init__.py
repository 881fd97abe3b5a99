"""What the tests share: the repository root, the running-service rig and the vcan harness."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
