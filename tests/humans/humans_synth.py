"""Reference data paths for the human-fitting tests (synthetic bodies live in evaluation.humans.synthetic)."""

from __future__ import annotations

from tests.conftest import SHARED_DATA

POSE2SIM = SHARED_DATA / "pose2sim_lab" / "Pose2Sim" / "S00_Demo_Session"
POSE2SIM_TRIAL = POSE2SIM / "S00_P00_SingleParticipant" / "S00_P00_T01_BalancingTrial"
