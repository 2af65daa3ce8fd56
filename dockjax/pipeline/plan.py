"""What a config asks the pipeline to make: its stages, the offline learners, the fine-tune
runs, the online baselines (and a curriculum's schedule), and each policy's row label and
type in Table 4 and the stage that exports it."""

from __future__ import annotations

import dataclasses

STAGES = ("expert", "offline", "finetune", "baselines", "evaluate", "report")
OFFLINE_ALGOS = ("bc", "td3bc", "iql")
# The stages that train every seed's runs side by side in one program (vmapped runs).
BATCHED_STAGES = ("offline", "finetune", "baselines")

BASELINES = ("ppo_scratch", "ppo_curriculum", "amp_curriculum")


@dataclasses.dataclass(frozen=True)
class Baseline:
    curriculum: bool  # pre-dock flight first, then docking from that stage's policy
    amp: bool  # AMP's style reward (the discriminator hook) on


BASELINE_SPECS = {"ppo_scratch": Baseline(curriculum=False, amp=False),
                  "ppo_curriculum": Baseline(curriculum=True, amp=False),
                  "amp_curriculum": Baseline(curriculum=True, amp=True)}

ALGO_TYPE = {"expert": "rule-based", "bc": "offline", "td3bc": "offline", "iql": "offline",
             "td3bc_ppo": "offline-to-online", "iql_ppo": "offline-to-online",
             "td3bc_ppo_warmup": "offline-to-online", "iql_ppo_warmup": "offline-to-online",
             "ppo_scratch": "online", "ppo_curriculum": "online", "amp_curriculum": "online"}
DISPLAY = {"expert": "Expert", "bc": "BC", "td3bc": "TD3BC", "iql": "IQL", "td3bc_ppo": "TD3BC+PPO",
           "iql_ppo": "IQL+PPO", "td3bc_ppo_warmup": "TD3BC+PPO, critic warm-up",
           "iql_ppo_warmup": "IQL+PPO, critic warm-up", "ppo_scratch": "PPO", "ppo_curriculum": "PPO CL",
           "amp_curriculum": "AMP CL"}  # CL: curriculum learning, the paper's names


def stage_exporting(name: str) -> str | None:
    """The stage that exports policy NAME (WORKDIR/policies/NAME.npz), or None for a name no
    stage writes. A curriculum's first stage (baselines/NAME/stage1.npz) is the baselines'."""
    if name in OFFLINE_ALGOS:
        return "offline"
    if name in BASELINES or name == "stage1":
        return "baselines"
    src, _, rest = name.partition("_")
    return "finetune" if src in OFFLINE_ALGOS and rest in ("ppo", "ppo_warmup") else None


def finetune_runs(config) -> dict[str, int]:
    """Policy name -> critic warm-up rounds of each fine-tune run: the main one, and with
    config.finetune.warmup_ablation_rounds > 0 the same run with that much critic warm-up,
    so the report shows what the warm-up does."""
    src = config.finetune.init_from
    runs = {f"{src}_ppo": int(config.finetune.ppo.critic_warmup_rounds)}
    if config.finetune.warmup_ablation_rounds > 0:
        runs[f"{src}_ppo_warmup"] = int(config.finetune.warmup_ablation_rounds)
    return runs


def predock_rounds(baselines) -> int:
    """Rounds a curriculum spends on the pre-dock stage; the rest of the budget docks."""
    return int(round(baselines.ppo.rounds * baselines.predock_fraction))
