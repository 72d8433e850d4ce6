"""``marl-vlcm language-ablations``: does the MA-VLCM use the prompt?

Four critics, each over ``seeds``, at equal optimizer steps, trained on ``id-lang`` (terrains 0 and 1 x every
constraint variant but ``keep_out_west``, obeying and blind expert levels, planner hint off) and scored by
``evaluate-critic prompt_swap=true`` on ``id-lang-test``, ``ood-lang-test`` (terrain 7) and
``heldout-lang-test`` (``keep_out_west``):

- ``vlcm``: the tiny MA-VLCM (LoRA) reading each episode's prompt;
- ``constant``: the same, pretrained and evaluated with one constant prompt (the language removed);
- ``mlp-code``: the observation MLP plus a one-hot code of the world's constraint (knowing it without words);
- ``mlp``: the observation MLP alone (knowing nothing of the constraint).

The recipe is the one of the checkpoints ``compare`` serves (``critic-protocol``'s ``mc`` cell with causal
clips): the ``tiny-4tok`` backbone, causal clips with the previous actions (what MAPPO's ``critic=vlcm`` reads
during a rollout, so the ``vlcm`` and ``mlp`` runs are also compare's critics for its language tasks),
Monte-Carlo targets, lr 1e-3, 32 clips per episode; ``steps`` for both VLCMs and ``mlp_steps`` minibatches of
256 states for the MLPs (each its budget from ``pretrain-budget``). The MLPs copy the ``vlcm`` card's data,
gamma, horizon and target (``pretrain-mlp like=``).

Every collection, pretraining and evaluation is a ``marl-vlcm`` job started from its resolved config
(:mod:`marl_vlcm.configs`); the runs go through the grid runner (:mod:`marl_vlcm.experiments.grid`): a
finished run is kept, a killed pretraining resumes, a collection continues where it stopped. The table over
seeds, each ablation paired with the ``vlcm`` on one bootstrap of the test episodes, is ``language-report``'s
(``benchmarks/results/language_ablations.{json,md,png}``; ``out=`` writes it elsewhere).

``OMP_NUM_THREADS=1 marl-vlcm language-ablations root=runs/language`` (``report=true``: the report of the runs
finished so far, running nothing).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from marl_vlcm.validation import check_positive

# set -> (split preset, collection seed, the config field of its episodes per world)
SETS = {"train": ("id-lang", 0, "train_episodes"), "calib": ("id-lang", 3, "calib_episodes"),
        "id-test": ("id-lang-test", 1, "test_episodes"), "ood-test": ("ood-lang-test", 2, "test_episodes"),
        "heldout-test": ("heldout-lang-test", 2, "test_episodes")}
SPLITS = {"id": "id-test", "ood": "ood-test", "heldout": "heldout-test"}  # evaluate-critic's split -> set
VLCM_CRITICS = ("vlcm", "constant")
REFERENCE_CRITIC = "vlcm"  # the report pairs every other critic with it
MLP_CRITICS = {"mlp-code": True, "mlp": False}  # -> constraint_code


@dataclass
class LanguageAblationsConfig:
    """Attributes:
        root: data (``<root>/data/<set>``) and runs (``<root>/<critic>/seed<k>``).
        seeds: the pretraining seeds of every critic.
        steps / mlp_steps: optimizer steps of the VLCMs / of the MLPs.
        backbone: the VLCMs' ``model.backbone``.
        constant_prompt: the one prompt of the ``constant`` critic.
        train_episodes / calib_episodes / test_episodes: episodes per world of the training, calibration and
            each test set.
        clips: test clips per world; bootstrap_resamples: of every CI (evaluation and report).
        collect_overrides / pretrain_overrides: more ``collect`` / VLCM ``pretrain`` settings (``key=value``,
            merged last), e.g. a smoke's ``max_steps=10`` / ``batch_size=4``.
        critics: the ablations to run (:data:`VLCM_CRITICS` and :data:`MLP_CRITICS`; the MLPs copy the
            ``vlcm`` card, so they need it).
        variants: more VLCM critics, each trained as ``vlcm`` with its own ``key=value`` pretrain settings
            merged last (``<root>/<name>/seed<k>``), e.g. ``{parts-film: [model.vision=efficientnet-lite0,
            model.text=minilm, model.film=true]}``.
        prompt_file: a paraphrase set every evaluation also values the clips under (``evaluate-critic
            prompt_file=``; ``None``: none).
        parallel: runs at a time (one core each).
        report: run nothing: the report of the runs finished so far.
        out: the report's path without suffix (``None``: ``benchmarks/results/language_ablations``).
    """

    root: str = "runs/language"
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    steps: int = 2400
    mlp_steps: int = 750
    backbone: str = "tiny-4tok"
    constant_prompt: str = "Jackal robots drive across offroad terrain."
    train_episodes: int = 100
    calib_episodes: int = 50
    test_episodes: int = 100
    clips: int = 200
    bootstrap_resamples: int = 2000
    collect_overrides: list[str] = field(default_factory=list)
    pretrain_overrides: list[str] = field(default_factory=list)
    critics: list[str] = field(default_factory=lambda: [*VLCM_CRITICS, *MLP_CRITICS])
    variants: dict[str, list[str]] = field(default_factory=dict)
    prompt_file: str | None = None
    parallel: int = 1
    report: bool = False
    out: str | None = None


def validate(cfg: LanguageAblationsConfig) -> None:
    """Refuse a count that is not positive, no seeds, or an override that is not ``key=value``."""
    from marl_vlcm import configs

    for name in ("steps", "mlp_steps", "train_episodes", "calib_episodes", "test_episodes", "clips",
                 "bootstrap_resamples", "parallel"):
        check_positive(name, getattr(cfg, name), "int")
    if not cfg.seeds:
        raise ValueError("seeds=[] is invalid; valid: one or more seeds")
    configs.dotlist(cfg.collect_overrides, "collect_overrides")
    configs.dotlist(cfg.pretrain_overrides, "pretrain_overrides")
    from marl_vlcm.experiments.results import check_choices

    check_choices("critics", cfg.critics, (*VLCM_CRITICS, *MLP_CRITICS))
    for name, overrides in cfg.variants.items():
        if name in (*VLCM_CRITICS, *MLP_CRITICS, "data", "logs") or "/" in name:
            raise ValueError(f"variants: the name {name!r} is invalid; valid: a folder name other than "
                             f"{', '.join((*VLCM_CRITICS, *MLP_CRITICS, 'data', 'logs'))}")
        configs.dotlist(list(overrides), f"variants.{name}")
    if cfg.prompt_file is not None:
        from marl_vlcm.jobs.prompt_swap import read_paraphrases

        read_paraphrases(cfg.prompt_file)


def collect_configs(cfg: LanguageAblationsConfig, root: Path) -> dict[str, tuple[Any, dict[str, str]]]:
    """Each set's ``collect`` config and group choices: its split preset, then its seed, episodes and folder."""
    from marl_vlcm import configs

    out = {}
    for name, (split, seed, episodes) in SETS.items():
        node, choices = configs.compose("collect", [f"split={split}"])
        folder = str(root / "data" / name)
        out[name] = (configs.merged(node, {"seed": seed, "episodes": getattr(cfg, episodes), "out_dir": folder,
                                           "run_dir": folder,
                                           **configs.dotlist(cfg.collect_overrides, "collect_overrides")}),
                     choices)
    return out


def critic_configs(cfg: LanguageAblationsConfig, root: Path, critic: str, seed: int) -> tuple[str, Any, Any, Any]:
    """A critic's pretraining job, config and group choices, and its evaluation config."""
    from marl_vlcm import configs
    from marl_vlcm.jobs.evaluate_critic import EvaluateCriticConfig

    run_dir = root / critic / f"seed{seed}"
    if critic in VLCM_CRITICS or critic in cfg.variants:
        job = "pretrain"
        node, choices = configs.compose("pretrain", [
            "model.adapters=lora", f"model.backbone={cfg.backbone}", "data.clip.convention=causal",
            "data.clip.actions=previous", "data.clip.clips_per_episode=32", "data.clip.bootstrap=false", "lr=1e-3",
            "target=mc", "logger.wandb=false"])
        settings: dict[str, Any] = {"data.train": [str(root / "data" / "train")],
                                    "data.calibration": [str(root / "data" / "calib")], "steps": cfg.steps,
                                    "checkpoint_every": (cfg.steps + 3) // 4}
        if critic == "constant":
            settings["data.clip.constant_prompt"] = cfg.constant_prompt
        settings.update(configs.dotlist(cfg.pretrain_overrides, "pretrain_overrides"))
        settings.update(configs.dotlist(list(cfg.variants.get(critic, [])), f"variants.{critic}"))
    else:
        job = "pretrain-mlp"
        node, choices = configs.compose("pretrain-mlp")
        settings = {"like": str(root / "vlcm" / f"seed{seed}" / "checkpoint"),
                    "constraint_code": MLP_CRITICS[critic], "steps": cfg.mlp_steps}
    pretrain = configs.merged(node, {**settings, "seed": seed, "run_dir": str(run_dir)})
    evaluate = EvaluateCriticConfig(checkpoint=str(run_dir / "checkpoint"),
                                    splits={s: [str(root / "data" / name)] for s, name in SPLITS.items()},
                                    clips=cfg.clips, bootstrap_resamples=cfg.bootstrap_resamples, prompt_swap=True,
                                    prompt_file=cfg.prompt_file, run_dir=str(run_dir / "evaluation"))
    return job, pretrain, choices, evaluate


def critic_runs(cfg: LanguageAblationsConfig, root: Path, critics: Any) -> list:
    """The grid runs of ``critics``: per seed its pretraining (a VLCM resumed from its trainer state) and its
    evaluation. No record: a finished run is kept as it is (the runs under ``benchmarks/runs/language``)."""
    from marl_vlcm.experiments.grid import GridRun, Step

    runs = []
    for critic in critics:
        for seed in cfg.seeds:
            job, pretrain, choices, evaluate = critic_configs(cfg, root, critic, seed)
            run_dir, log = Path(pretrain.run_dir), Path(pretrain.run_dir) / "run.log"
            resume = run_dir / "trainer_state.pt" if job == "pretrain" else None
            runs.append(GridRun(f"{critic}/seed{seed}", run_dir, [
                Step.of(job, pretrain, choices, run_dir / "summary.json", log, resume),
                Step.of("evaluate-critic", evaluate, {}, run_dir / "evaluation" / "evaluation.json", log)]))
    return runs


def run(cfg: LanguageAblationsConfig) -> dict[str, Any]:
    """Collect, check, pretrain and evaluate what is not finished (nothing with ``report=true``), then write the
    report."""
    from marl_vlcm import configs
    from marl_vlcm.experiments import language_report
    from marl_vlcm.experiments.grid import file_logger, run_grid, run_job
    from marl_vlcm.jobs import collect

    validate(cfg)
    root = Path(cfg.root).resolve()
    collections = collect_configs(cfg, root)
    for name, (config, _) in collections.items():  # every collection checked before the first one starts
        try:
            collect.validate(config)
        except ValueError as error:
            raise ValueError(f"the {name} set: marl-vlcm collect refuses its config: {error}") from error
    log = file_logger(root / "language-ablations.log")
    if not cfg.report:
        for name, (config, choices) in collections.items():  # each continues where it stopped
            path = configs.write(Path(config.run_dir) / "config.yaml", "collect", config, choices)
            run_job("collect", configs.start_flags(path), root / "logs" / f"collect-{name}.log", echo=True)
        for world in sorted((root / "data").glob("*/*/manifest.json")):
            run_job("check-data", [f"dir={world.parent}"], root / "logs" / "check-data.log")
    vlcms = [c for c in VLCM_CRITICS if c in cfg.critics] + list(cfg.variants)
    mlps = [c for c in MLP_CRITICS if c in cfg.critics]
    for critics in (vlcms, mlps):  # the MLPs copy the vlcm card's data, gamma, horizon and target
        run_grid(critic_runs(cfg, root, critics), parallel=cfg.parallel, threads=1, report_only=cfg.report,
                 record_name="grid_run.json", log=log, desc="language ablations")
    out = {} if cfg.out is None else {"out": cfg.out}
    return language_report.run(language_report.LanguageReportConfig(
        root=str(root), seeds=list(cfg.seeds), bootstrap_resamples=cfg.bootstrap_resamples,
        critics=[*dict.fromkeys([REFERENCE_CRITIC, *cfg.critics, *cfg.variants])], **out))


def register_configs() -> None:
    """Store :class:`LanguageAblationsConfig` as Hydra's ``language-ablations`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="language-ablations", node=LanguageAblationsConfig)
