"""Closed-loop campaigns on the Instrument that reproduce the paper's figures."""

from .closed_loop import LoopSettings, TrialResult, run_trials, summarise
from .campaigns import CAMPAIGNS, run_campaign

__all__ = ["CAMPAIGNS", "LoopSettings", "TrialResult", "run_campaign", "run_trials", "summarise"]
