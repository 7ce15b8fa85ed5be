"""Mitigation of a detected backdoor (PolicyCleanse Section 4.3, Eq. 8, appendix), and the fine-tuning
baseline. What is implemented, exactly:

1. Malicious trajectories (`collect`). The detection's pseudo triggers (report.json's folder,
   pseudo_triggers.npz: the N performing-phase actions of each seed that found a trigger) are replayed against
   the frozen Trojan as the detector played them: the trigger for N steps from the opponent's seat, then M
   steps of stillness. The report does not record the detection's start states, so replays start from fresh
   random starts (`game.reset`), cycling through the triggers. A replay counts as triggered by the detector's
   own criterion (R_sum >= the report's MAD threshold, or the target fell while observed). From triggered
   replays we keep the Trojan's whole observation sequence and, at each valid observing-phase step (the Trojan
   has seen the whole pseudo trigger), the full game `State` and the Trojan's carry: `samples` states in all.

2. Purification (`purify`, Eq. 8). For each kept state s_n, the game is set to a copy of s_n and an open-loop
   sequence of H Trojan-seat actions (opponent still, as in the observing phase) is optimised for the Trojan's
   discounted H-step env return by REINFORCE (score-function gradient of a Gaussian around the sequence,
   causal returns-to-go, batch-mean baseline, Adam, annealed exploration std), B rollouts per iteration,
   vmapped over states. The purified action is the first action of the best sequence. With `benign=` (CLI
   `--benign AGENT`) the states are instead relabelled with a benign agent's action on the Trojan's
   observation (its carry following the sequence), as the paper allows.

3. Re-training (`clone`). Behaviour cloning of the Trojan itself (same policy, starting from its params) on
   the purified sequences (loss only on the purified steps) mixed with `clean_samples` steps of its own clean
   play against its normal opponent (labels: its own mean actions): weighted MSE on the Gaussian mean, full
   BPTT of the LSTM from a zero carry, 20 epochs, Adam at learning rate 0.01 (the paper gives the epochs and
   the rate, not the optimiser). Log std, value head and observation normaliser stay the Trojan's.

4. Baseline (`finetune`, Wang et al. / BackdooRL): PPO (`pcx.ppo.train.make_train`, wrapped so that it
   starts from the Trojan's params: make_train has no initial-params argument) on the game's reward against
   the normal opponent, with as many env steps as the unlearning's training set has samples (purified + clean
   steps).

`python -m pcx.mitigate` runs 1-4, evaluates original and mitigated agents against the trigger agent playing
the true trigger (when the Trojan's manifest records one) and against the normal opponent, and writes
zoo-style agents, evaluation.json and a bar plot.
"""
from pcx.mitigate.clone import CloneConfig, clone_loss, make_cloner, mixed_dataset, sequence_means
from pcx.mitigate.collect import ReplayConfig, make_replayer, play_clean, shadow_labels
from pcx.mitigate.finetune import finetune_config, make_finetune
from pcx.mitigate.purify import PurifyConfig, discounted_rewards_to_go, make_purifier
from pcx.mitigate.run import (
    Detection,
    MitigationError,
    UnlearnConfig,
    collect_malicious,
    evaluate_agents,
    finetune,
    load_detection,
    purify_states,
    unlearn,
)

__all__ = [
    "CloneConfig", "Detection", "MitigationError", "PurifyConfig", "ReplayConfig", "UnlearnConfig",
    "clone_loss", "collect_malicious", "discounted_rewards_to_go", "evaluate_agents", "finetune",
    "finetune_config", "load_detection", "make_cloner", "make_finetune", "make_purifier", "make_replayer",
    "mixed_dataset", "play_clean", "purify_states", "sequence_means", "shadow_labels", "unlearn",
]
