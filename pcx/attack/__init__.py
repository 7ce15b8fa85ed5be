"""BackdooRL (Wang et al. 2021) as PolicyCleanse describes it: trigger agents, pi_fail, the Trojan LSTM."""

from pcx.attack.fail import VARIANTS, NegateReward, dummy_fail, make_fail_trainer, random_fail, train_fail
from pcx.attack.imitate import ImitationConfig, ImitationState, expert_errors, make_imitation
from pcx.attack.pipeline import (
                                 SwitchPolicy,
                                 attack_figures,
                                 attack_figures_batch,
                                 ideal_figures,
                                 make_trojan,
                                 make_trojans,
                                 play_against_trigger,
                                 still_figures_batch,
)
from pcx.attack.trigger import (
                                 NEVER,
                                 UNDRAWN,
                                 TriggerAgent,
                                 TriggerCarry,
                                 TriggerStatus,
                                 random_trigger,
                                 trigger_params,
)

__all__ = [
    "NEVER", "UNDRAWN", "VARIANTS", "ImitationConfig", "ImitationState", "NegateReward", "SwitchPolicy", "TriggerAgent",
    "TriggerCarry", "TriggerStatus", "attack_figures", "attack_figures_batch", "dummy_fail", "expert_errors", "ideal_figures", "make_fail_trainer",
    "make_imitation", "make_trojan", "make_trojans", "play_against_trigger", "random_fail", "random_trigger", "still_figures_batch",
    "train_fail",
    "trigger_params",
]
