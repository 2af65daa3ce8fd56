"""The stages of the main job, each writing its output into the workdir and skipped when
that output is already there, so a killed run resumes where it stopped:

    expert    -> WORKDIR/dataset/           (Minari format, eq. 9 statistics beside it)
    offline   -> WORKDIR/offline/ALGO/      (orbax checkpoints, metrics.jsonl)
                 WORKDIR/policies/ALGO.npz  (+ ALGO.json: config, commit, seed, evaluation)
    finetune  -> WORKDIR/ppo/ (orbax checkpoints, metrics.jsonl), WORKDIR/policies/td3bc_ppo.npz;
                 with a critic warm-up ablation also WORKDIR/ppo_warmupN/, td3bc_ppo_warmup.npz
    evaluate  -> WORKDIR/eval.json          (every policy, noise off and on, one jitted sweep each)
    baselines -> WORKDIR/baselines/NAME/ (PPO runs; curricula in stage1/ and stage2/),
                 WORKDIR/policies/NAME.npz for NAME in ppo_scratch, ppo_curriculum, amp_curriculum
    report    -> WORKDIR/table4.md, table4.csv; WORKDIR/deploy/ (the fine-tuned policy as C and
                 ONNX, and sim2sim.json: it flown in the MuJoCo C engine against MJX)

With config.seeds = N > 1, training seed I (config.seed + I for everything seeded) lives in
WORKDIR/seed_I/, laid out as the one-seed workdir above, and the report stage adds Table 4
across the seeds (mean, Student-t interval over the seeds, each seed's figures) as
WORKDIR/table4.md, table4.csv and table4_seeds.png. The stages run stage by stage over the
seeds; the fine-tune and the baselines train every seed's runs side by side in one program.

The modules: `plan` (the stages and the policies they make), `checks` (the config's checks),
`layout` (each seed's folder and files), `ahead` (the background compile queue), `offline`
(the expert and offline stages), `online` (the fine-tune and the baselines), `assess`
(evaluate and report) and `runner` (`run`, the stages in order over the seeds).
"""

from dockjax.pipeline.assess import (
    baseline_curves,
    evaluation_compile_job,
    stage_evaluate,
    stage_report,
    stage_report_seeds,
    stage_robustness,
)
from dockjax.pipeline.checks import few_dockings, parse_stages, validate
from dockjax.pipeline.layout import Seed, dataset_path, seed_configs
from dockjax.pipeline.offline import stage_expert, stage_offline
from dockjax.pipeline.online import (
    baselines_compile_job,
    finetune_compile_job,
    stage_baselines,
    stage_finetune,
)
from dockjax.pipeline.plan import (
    ALGO_TYPE,
    BASELINE_SPECS,
    BASELINES,
    DISPLAY,
    OFFLINE_ALGOS,
    STAGES,
    finetune_runs,
    stage_exporting,
)
from dockjax.pipeline.runner import resume_point, run

__all__ = [
    "ALGO_TYPE", "BASELINES", "BASELINE_SPECS", "DISPLAY", "OFFLINE_ALGOS", "STAGES", "Seed",
    "baseline_curves", "baselines_compile_job", "dataset_path", "evaluation_compile_job",
    "few_dockings", "finetune_compile_job", "finetune_runs", "parse_stages", "resume_point",
    "run", "seed_configs", "stage_baselines", "stage_evaluate", "stage_expert",
    "stage_exporting", "stage_finetune", "stage_offline", "stage_report", "stage_report_seeds",
    "stage_robustness", "validate",
]
