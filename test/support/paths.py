"""Paths of the repository the tests run from."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / 'config' / 'scenarios'
PAPER = SCENARIOS / 'paper_circle.yaml'
