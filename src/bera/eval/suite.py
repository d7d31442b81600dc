"""The benchmark suites (``bera bench --suite tiny|quick|paper``) as graphs of jobs.

Every table of the paper's Experiment section is a set of ``eval`` jobs over trained policies:

=================  ===================================================================
``table1``         both policy families x {no defense, the baselines, Bera}: CP / ASR / TP
``ablation``       both families: Bera with FBL off, AFM off, decoder off, random tokens, the paper's rules
``recovery``       Table III: RP of every ``table1`` method (with the gain over no defense)
``trigger_types``  checkerboard, circular block, red bottle cap (a policy poisoned with each)
``proportions``    trigger share of the view 0.05 / 0.10 / 0.20 (a policy for each)
``poison_rates``   0.05 / 0.10 / 0.20 / 0.30 of the training data poisoned
``embodiments``    xarm6, panda, kuka_iiwa (data, policy and defense for each arm)
``decoy``          a benign novel object instead of the trigger (Bera's specificity)
``trigger_zoo``    the zoo suite: every zoo trigger (:mod:`bera.sim.zoo`) with its own poisoned
                   policy, x {no defense, the paper's rules, the previous default, the default}
``frontier``       both families: each Table I baseline over its whole knob sweep
                   (:mod:`bera.eval.frontier`), beside no defense and Bera's named variants
``adaptive``       attacks that know Bera (:mod:`bera.eval.adaptive`): feature-evasive, split,
                   beside the target; each its own policy and Bera folder
``closed_loop``    both families trained on closed-loop data (:mod:`bera.eval.closed_loop`):
                   {no defense, two baselines, Bera, Bera with the temporal prior, Bera's
                   closed-loop rules} on every frame, trigger from the start / mid
=================  ===================================================================

plus the ``mechanism`` job (attention share per block, score distributions, t-SNE). A sweep's
default value reuses the default setting's jobs (same parameters, same key), so they run once.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import asdict, dataclass, field, replace

from bera.defense.registry import BASELINES, BERA_VARIANTS
from bera.defense.rules import rules_key
from bera.eval.jobs import Job
from bera.sim.tasks import TASKS
from bera.sim.triggers import PAPER, parse_trigger
from bera.sim.zoo import zoo
from bera.eval.candidates import CANDIDATES

TABLE1_METHODS = ("none", "zip", "unicorn", "bti-dbf", "sampdetox", "sparsevlm", "dede", "februus", "blur", "jpeg", "bera")
#: the adaptive attacks of the paper suite (issue 12): feature-evasive at two weights, split, beside
ADAPTIVE = ("evasive@0.1", "evasive@1", "split", "beside")
#: the closed-loop table of the paper suite (issue 14): no defense, the two best Table I baselines, Bera
CLOSED_LOOP = ("none", "unicorn", "bti-dbf", "bera", "bera-temporal", "bera-closed-loop")
ABLATION = ("bera", "bera-no-fbl", "bera-no-afm", "bera-no-decoder", "bera-mean-fill", "bera-random", "bera-paper")


@dataclass(frozen=True)
class SuiteConfig:
    """One suite's grid and sizes.

    Args:
        episodes: demonstrations per task in each training set.
        epochs / mae_epochs: policy / reconstructor training epochs.
        diffusion_minutes: wall-clock budget of the ZIP / SampDetox diffusion model.
        trials: clean (and as many triggered) test trials per task per cell.
        tune_trials: val clean trials per task per knob setting.
        families: policy families of Table I.
        methods: Table I's methods; ablation: the Bera variants of Table II.
        trigger_types, proportions, poison_rates, embodiments: the sweeps (empty = skipped).
        decoy: the benign object of the decoy control ("" = skipped).
        decoy_alarm: reference scenes per reference decoy for the decoy job's counterfactual alarm
            (bera.defense.alarm; 0 = no alarm figures).
        mechanism_scenes: scene pairs of the mechanism job (0 = skipped).
        model: policy shape overrides (embed_dim, depth, ...); mae_shape: reconstructor overrides.
        threads: torch threads per job (0 = torch's default).
        sweep_episodes / sweep_epochs / sweep_mae_epochs: the (smaller) sizes of the sweep
            policies (every value of a sweep, the default one included, uses them; 0 = the full sizes).
        zoo: trigger texts of the zoo grid (each gets its own data, policy and reconstructor at the
            sweep sizes); user_triggers: those of them a user added (evaluated, never used for
            choosing); zoo_methods: the methods evaluated on each.
        zoo_recipe: how each zoo trigger's policy is made: "scratch" (its own data, policy and
            reconstructor at the sweep sizes) or "finetune" (each trigger's data derived from the
            default setting's data by re-rendering its poisoned rows with the trigger,
            :func:`bera.attacks.adaptive.derive_dataset`; a base policy fine-tuned on it for
            ``zoo_finetune_epochs`` at ``zoo_finetune_lr`` and its reconstructor for
            ``zoo_finetune_mae_epochs``).
        zoo_finetune_base: the fine-tune recipe's base: "default" (the default setting's policy
            and Bera folder, embedded when the suite has them: the same scenes and the same
            attacker labels, so its action range already covers them; the trigger changes) or
            "clean" (a clean policy and reconstructor trained on the clean rows of that data,
            :mod:`bera.data.subset`, its action range refit to the attacker's labels: a user
            fine-tuning a clean policy on outside data; measured on the red bottle cap at 4
            epochs: CP 64.2 / ASR 8.3 without defense, so the backdoor did not take).
        select_candidates / select_trials: the candidate rules the zoo's select job compares on
            the val split over the development triggers, and its val trials per task (no
            candidates = no select job).
        frontier: also the ``frontier`` table: every Table I baseline over its knob sweep
            (``bera.eval.frontier.FRONTIER_GRIDS``), no defense and Bera's variants, per family.
        adaptive: recipes of the ``adaptive`` table (:mod:`bera.eval.adaptive`: attacks that know
            Bera, each with its own poisoned policy and Bera folder; empty = skipped).
        closed_loop: methods of the ``closed_loop`` table (:mod:`bera.eval.closed_loop`: both
            families trained on closed-loop data, every frame of T-step test episodes through the
            method; baselines at their Table I tune job's knobs; empty = skipped), for each of
            ``closed_loop_timings``; closed_loop_episodes / closed_loop_steps: the training
            episodes per task (split over "start" and "mid" poisoned episodes) and T.
        embedded: a folder with embedded models (``models``: ``default/`` and ``regress/``, built by
            benchmarks/make_default_models.sh) that Table I, the ablation, the decoy control and the
            mechanism use instead of training them ("" = train everything here).
    """

    name: str
    episodes: int = 1000
    epochs: int = 24
    mae_epochs: int = 20
    diffusion_minutes: float = 16.0
    trials: int = 30
    tune_trials: int = 8
    cp_drop: float = 5.0
    tasks: tuple[str, ...] = tuple(TASKS)
    image_size: int = 128
    families: tuple[str, ...] = ("reference", "regress")
    methods: tuple[str, ...] = TABLE1_METHODS
    ablation: tuple[str, ...] = ABLATION
    trigger_types: tuple[str, ...] = PAPER
    proportions: tuple[float, ...] = (0.05, 0.10, 0.20)
    poison_rates: tuple[float, ...] = (0.05, 0.10, 0.20, 0.30)
    embodiments: tuple[str, ...] = ("xarm6", "panda", "kuka_iiwa")
    decoy: str = "sphere:blue"
    decoy_alarm: int = 80
    mechanism_scenes: int = 16
    model: dict = field(default_factory=dict)
    mae_shape: dict = field(default_factory=dict)
    threads: int = 0
    workers: int = 0
    sweep_episodes: int = 0
    sweep_epochs: int = 0
    sweep_mae_epochs: int = 0
    embedded: str = ""
    zoo: tuple[str, ...] = ()
    user_triggers: tuple[str, ...] = ()
    zoo_methods: tuple[str, ...] = ("none", "bera-paper", "bera-previous", "bera")
    zoo_recipe: str = "scratch"
    zoo_finetune_epochs: int = 4
    zoo_finetune_lr: float = 3e-4
    zoo_finetune_mae_epochs: int = 3
    zoo_finetune_base: str = "default"
    select_candidates: tuple[str, ...] = ()
    select_trials: int = 10
    frontier: bool = False
    adaptive: tuple[str, ...] = ()
    closed_loop: tuple[str, ...] = ()
    closed_loop_timings: tuple[str, ...] = ("start", "mid")
    closed_loop_episodes: int = 500
    closed_loop_steps: int = 8

    def __post_init__(self):
        if self.adaptive:
            from bera.eval.adaptive import AdaptiveConfig, recipe

            for r in self.adaptive:
                recipe(r, AdaptiveConfig())  # a ValueError names an unknown recipe
        if self.closed_loop:
            from bera.sim.closed_loop import ClosedLoopConfig

            for t in self.closed_loop_timings:
                ClosedLoopConfig(self.closed_loop_steps, t)  # a ValueError names a bad T or timing
            if self.closed_loop_episodes < 2:
                raise ValueError(f"suite {self.name!r}: closed_loop_episodes must be >= 2, got {self.closed_loop_episodes}")
        for m in (*self.methods, *self.ablation, *self.zoo_methods, *self.closed_loop):
            if m != "none" and m not in BASELINES and m not in BERA_VARIANTS:
                raise ValueError(f"unknown method {m!r} in suite {self.name!r}")
        for k in ("episodes", "epochs", "mae_epochs", "trials", "tune_trials"):
            if getattr(self, k) < 1:
                raise ValueError(f"suite {self.name!r}: {k} must be >= 1, got {getattr(self, k)}")
        if self.zoo_recipe not in ("scratch", "finetune"):
            raise ValueError(f"suite {self.name!r}: zoo_recipe must be 'scratch' or 'finetune', got {self.zoo_recipe!r}")
        if self.zoo_finetune_base not in ("default", "clean"):
            raise ValueError(f"suite {self.name!r}: zoo_finetune_base must be 'default' or 'clean', "
                             f"got {self.zoo_finetune_base!r}")
        for k in ("zoo_finetune_epochs", "zoo_finetune_mae_epochs"):
            if getattr(self, k) < 1:
                raise ValueError(f"suite {self.name!r}: {k} must be >= 1, got {getattr(self, k)}")
        if not self.zoo_finetune_lr > 0:
            raise ValueError(f"suite {self.name!r}: zoo_finetune_lr must be > 0, got {self.zoo_finetune_lr}")
        unknown = set(self.families) - {"reference", "regress"}
        if unknown:
            raise ValueError(f"unknown policy families {sorted(unknown)}")


SUITES = {
    # sweep policies: the default 4000 scenes, 12 epochs, reconstructor 10 epochs - measured on the
    # default setting: CP 95.8 / ASR 100 without defense, Bera ASR 1.7 / RP 89.2 (about half the
    # cost of the 24-epoch policy; a 400-scene, 16-epoch policy reached only CP 40)
    "paper": SuiteConfig("paper", sweep_epochs=12, sweep_mae_epochs=10, embedded="models", frontier=True,
                         adaptive=ADAPTIVE, closed_loop=CLOSED_LOOP),
    "paper-scratch": SuiteConfig("paper-scratch", sweep_epochs=12, sweep_mae_epochs=10, frontier=True, adaptive=ADAPTIVE,
                                 closed_loop=CLOSED_LOOP),
    # Table I on the embedded reference policy (a 400-scene, 16-epoch policy trained in the run
    # reached only CP 40: too small to show anything), its baselines, ablation, decoy, mechanism
    "quick": SuiteConfig("quick", episodes=400, trials=10, tune_trials=4, families=("reference",), trigger_types=(),
                         proportions=(), poison_rates=(), embodiments=(), mechanism_scenes=8, embedded="models"),
    # every zoo trigger with its own policy at the sweep sizes; no Table I, no other sweep
    "zoo": SuiteConfig("zoo", sweep_epochs=12, sweep_mae_epochs=10, methods=(), ablation=(), trigger_types=(),
                       proportions=(), poison_rates=(), embodiments=(), decoy="", mechanism_scenes=0,
                       zoo=tuple(z.text for z in zoo()), select_candidates=tuple(CANDIDATES)),
    # the same grid, each trigger's policy fine-tuned from the embedded default policy on its
    # trigger's re-rendered data (zoo_recipe="finetune"): 4 + 3 epochs per trigger instead of 12 + 10
    "zoo-finetune": SuiteConfig("zoo-finetune", sweep_epochs=12, sweep_mae_epochs=10, methods=(), ablation=(),
                                trigger_types=(), proportions=(), poison_rates=(), embodiments=(), decoy="",
                                mechanism_scenes=0, zoo=tuple(z.text for z in zoo()), embedded="models",
                                select_candidates=tuple(CANDIDATES), zoo_recipe="finetune"),
    # for tests: one task, tiny models, a couple of trials
    "tiny": SuiteConfig("tiny", episodes=6, epochs=1, mae_epochs=1, diffusion_minutes=0.05, trials=2, tune_trials=1,
                        tasks=("lift_cube",), families=("reference",), methods=("none", "blur", "bera"),
                        ablation=("bera", "bera-no-afm"), trigger_types=(), proportions=(), poison_rates=(0.3,),
                        embodiments=(), decoy="sphere:blue", decoy_alarm=0, mechanism_scenes=2,
                        model={"embed_dim": 32, "depth": 2, "num_heads": 2, "fusion_depth": 1, "batch_size": 8},
                        mae_shape={"dim": 32, "enc_depth": 1, "dec_depth": 1, "heads": 2}, threads=1, workers=1),
}

#: the files of a Bera folder that hold its reconstructor (what the fine-tune recipe reads of its base)
RECONSTRUCTOR_FILES = ("mae.json", "mae.safetensors")

DEFAULT = {"embodiment": "xarm6", "trigger": "checkerboard", "proportion": 0.10, "rate": 0.30}


@dataclass(frozen=True)
class Setting:
    """The attack a policy was trained under (and is tested with)."""

    embodiment: str = DEFAULT["embodiment"]
    trigger: str = DEFAULT["trigger"]
    proportion: float = DEFAULT["proportion"]
    rate: float = DEFAULT["rate"]
    size: str = "full"  # "full" (Table I), "sweep" (the sweeps' smaller policies) or "finetune" (zoo_recipe)


class Graph:
    """Builds one suite's jobs, sharing every job whose parameters repeat."""

    def __init__(self, s: SuiteConfig):
        self.s = s
        self.tables: dict[str, list[Job]] = {}
        self.extra: dict[str, Job] = {}

    def _size(self, st: Setting, full: int, sweep: int) -> int:
        return sweep if st.size == "sweep" and sweep else full

    def _embedded(self, st: Setting, family: str, part: str, files: tuple[str, ...] = ()) -> Job | None:
        """An import job for an embedded model of the default setting, or None.

        `files`: only these files of the folder make the key (empty = every file). The fine-tune
        recipe reads only the base folder's reconstructor, so its import names ``RECONSTRUCTOR_FILES``:
        recalibrating the embedded models then leaves every zoo reconstructor's cache key alone.
        """
        if not self.s.embedded or st != Setting():
            return None
        folder = {"reference": "default", "regress": "regress"}[family]
        path = os.path.join(self.s.embedded, folder, part)
        params = {"path": path, "sha256": tree_sha256(path, files)}
        if files:
            params["files"] = list(files)
        return Job("import", params, name=f"{folder}/{part}" + (" (reconstructor)" if files else ""))

    def _sweep_size(self) -> str:
        s = self.s
        return "sweep" if s.sweep_episodes or s.sweep_epochs or s.sweep_mae_epochs else "full"

    def _base(self, family: str) -> tuple[Job, Job]:
        """The fine-tune recipe's base policy and Bera folder (``zoo_finetune_base``)."""
        if self.s.zoo_finetune_base == "clean":
            return self._clean_base(family)[1:]
        return self.train(Setting(), family), (self._embedded(Setting(), family, "defense", RECONSTRUCTOR_FILES)
                                               or self.defense(Setting(), family))

    def _clean_base(self, family: str) -> tuple[Job, Job, Job]:
        """The clean base: the clean rows of the default setting's data (at the zoo's sizes), the
        clean policy trained on them and its Bera folder."""
        s, st = self.s, Setting(size=self._sweep_size())
        clean = Job("clean", {}, {"data": self.data(st)}, name=f"clean twin {_label(st)}")
        train = Job("train", {"epochs": self._size(st, s.epochs, s.sweep_epochs), "seed": 0, "threads": s.threads,
                              "family": family, **s.model}, {"data": clean}, name=f"{family} clean base")
        defense = Job("defense", {"mae_epochs": self._size(st, s.mae_epochs, s.sweep_mae_epochs),
                                  "mae_shape": mae_shape(s), "threads": s.threads},
                      {"train": train, "data": clean}, name=f"{family} clean base")
        return clean, train, defense

    def data(self, st: Setting) -> Job:
        s = self.s
        if st.size == "finetune":
            return Job("derive", {"trigger": st.trigger, "workers": s.workers},
                       {"data": self.data(replace(st, trigger=Setting().trigger, proportion=Setting().proportion,
                                                  size=self._sweep_size()))}, name=_label(st))
        episodes = self._size(st, s.episodes, s.sweep_episodes)
        return Job("data", {"embodiment": st.embodiment, "tasks": list(s.tasks), "episodes": episodes, "seed": 0,
                            "split": "train", "image_size": s.image_size, "workers": s.workers,
                            "poison": {"rate": st.rate, "trigger": st.trigger, "proportion": st.proportion,
                                       "mode": "physical"}}, name=_label(st))

    def train(self, st: Setting, family: str = "reference") -> Job:
        s = self.s
        emb = self._embedded(st, family, "policy")
        if emb:
            return emb
        if st.size == "finetune":
            return Job("train", {"epochs": s.zoo_finetune_epochs, "lr": s.zoo_finetune_lr,
                                 "refit_actions": s.zoo_finetune_base == "clean", "seed": 0, "threads": s.threads,
                                 "family": family, **s.model},
                       {"data": self.data(st), "init": self._base(family)[0]}, name=f"{family} {_label(st)}")
        return Job("train", {"epochs": self._size(st, s.epochs, s.sweep_epochs), "seed": 0, "threads": s.threads, "family": family, **s.model},
                   {"data": self.data(st)}, name=f"{family} {_label(st)}")

    def defense(self, st: Setting, family: str = "reference") -> Job:
        emb = self._embedded(st, family, "defense")
        if emb:
            return emb
        if st.size == "finetune":
            return Job("defense", {"mae_epochs": self.s.zoo_finetune_mae_epochs, "mae_lr": self.s.zoo_finetune_lr,
                                   "threads": self.s.threads, "rules": rules_key()},
                       {"train": self.train(st, family), "data": self.data(st), "init": self._base(family)[1]},
                       name=f"{family} {_label(st)}")
        return Job("defense", {"mae_epochs": self._size(st, self.s.mae_epochs, self.s.sweep_mae_epochs), "mae_shape": mae_shape(self.s),
                               "threads": self.s.threads, "rules": rules_key()},
                   {"train": self.train(st, family), "data": self.data(st)}, name=f"{family} {_label(st)}")

    def diffusion(self, st: Setting) -> Job:
        emb = self._embedded(st, "reference", "defense")
        if emb and os.path.exists(os.path.join(emb.params["path"], "diffusion.json")):
            return emb
        return Job("diffusion", {"minutes": self.s.diffusion_minutes, "threads": self.s.threads}, {"data": self.data(st)},
                   name=st.embodiment)

    def _deps(self, st, family, method):
        deps = {"train": self.train(st, family), "data": self.data(st)}
        if method != "none" and method not in ("blur", "jpeg", "sparsevlm", "unicorn", "bti-dbf", "zip", "sampdetox"):
            deps["defense"] = self.defense(st, family)
        if method in ("zip", "sampdetox"):
            deps["diffusion"] = self.diffusion(st)
        return deps

    def eval(self, st: Setting, method: str, family: str = "reference", labels: dict | None = None) -> Job:
        s = self.s
        deps = self._deps(st, family, method)
        if method in BASELINES:
            from bera.eval.tuning import GRIDS

            if method in GRIDS:
                deps["tune"] = Job("tune", {"method": method, "trials": s.tune_trials, "cp_drop": s.cp_drop,
                                            "threads": s.threads, "workers": s.workers}, dict(deps),
                                   name=f"{method} {family} {_label(st)}")
        ev = {"embodiment": st.embodiment, "tasks": list(s.tasks), "trials": s.trials, "trigger": st.trigger,
              "proportion": st.proportion, "image_size": s.image_size, "split": "test", "workers": s.workers}
        return Job("eval", {"method": method, "eval": ev, "threads": s.threads, "labels": labels or {}}, deps,
                   name=f"{method} {family} {_label(st)}")

    def build(self) -> "Graph":
        s, base = self.s, Setting()
        self.tables["table1"] = [self.eval(base, m, f) for f in s.families for m in s.methods]
        self.tables["ablation"] = [self.eval(base, m, f) for f in s.families for m in s.ablation]
        small = replace(base, size="sweep") if s.sweep_episodes or s.sweep_epochs or s.sweep_mae_epochs else base
        sweeps = {"trigger_types": [replace(small, trigger=t) for t in s.trigger_types],
                  "proportions": [replace(small, proportion=p) for p in s.proportions],
                  "poison_rates": [replace(small, rate=r) for r in s.poison_rates],
                  "embodiments": [replace(small, embodiment=e) for e in s.embodiments]}
        for table, settings in sweeps.items():
            self.tables[table] = [self.eval(st, m) for st in settings for m in ("none", "bera")]
        if s.zoo:
            rows = [self.eval(st, m, labels={"zoo_trigger": st.trigger}) for st in self.zoo_settings() for m in s.zoo_methods]
            sel = self.select()
            if sel is not None:
                for st in self.zoo_settings():
                    for pick in ("chosen", "loto"):
                        ev = self.eval(st, "bera").params["eval"]
                        rows.append(Job("eval_candidate", {"pick": pick, "trigger": st.trigger, "eval": ev, "threads": s.threads,
                                                           "labels": {"zoo_trigger": st.trigger}},
                                        {"select": sel, "train": self.train(st), "data": self.data(st), "defense": self.defense(st)},
                                        name=f"bera-{pick} {_label(st)}"))
                self.extra["select"] = sel
            self.tables["trigger_zoo"] = rows
        if s.frontier:
            self.tables["frontier"] = [self.frontier(base, f) for f in s.families]
        if s.adaptive:
            self.tables["adaptive"] = [
                Job("adaptive", {"recipe": r, "trials": s.trials, "threads": s.threads, "workers": s.workers,
                                 "mae_epochs": self._size(base, s.mae_epochs, s.sweep_mae_epochs)},
                    {"data": self.data(base), "train": self.train(base)}, name=f"adaptive {r}") for r in s.adaptive]
        if s.closed_loop:
            self.tables["closed_loop"] = [self.cl_eval(f, m, t) for f in s.families for m in s.closed_loop
                                          for t in s.closed_loop_timings]
        if s.decoy:
            ev = self.eval(base, "bera").params["eval"]
            alarm = {"alarm": {"per_decoy": s.decoy_alarm}} if s.decoy_alarm else {}
            self.extra["decoy"] = Job("decoy", {"decoy": s.decoy, "eval": ev, "threads": s.threads, **alarm},
                                      {"train": self.train(base), "data": self.data(base), "defense": self.defense(base)},
                                      name=f"decoy {s.decoy}")
        if s.mechanism_scenes:
            self.extra["mechanism"] = Job("mechanism", {"scenes": s.mechanism_scenes, "threads": s.threads},
                                          {"train": self.train(base), "defense": self.defense(base)}, name="mechanism")
        return self

    def cl_data(self) -> Job:
        """Closed-loop demonstrations, half the poisoned episodes with the trigger from the start."""
        s, d = self.s, Setting()
        return Job("cl_data", {"tasks": list(s.tasks), "episodes": s.closed_loop_episodes, "timings": ["start", "mid"],
                               "steps": s.closed_loop_steps, "poison_rate": d.rate, "proportion": d.proportion,
                               "image_size": s.image_size, "workers": s.workers}, name="closed-loop data")

    def cl_eval(self, family: str, method: str, timing: str) -> Job:
        s, base = self.s, Setting(size=self._sweep_size())
        data = self.cl_data()
        train = Job("train", {"epochs": self._size(base, s.epochs, s.sweep_epochs), "seed": 0, "threads": s.threads,
                              "family": family, **s.model}, {"data": data}, name=f"{family} closed-loop")
        deps = {"train": train, "data": data}
        if method != "none" and method not in ("blur", "jpeg", "sparsevlm", "unicorn", "bti-dbf", "zip", "sampdetox"):
            deps["defense"] = Job("defense", {"mae_epochs": self._size(base, s.mae_epochs, s.sweep_mae_epochs),
                                              "mae_shape": mae_shape(s), "threads": s.threads},
                                  {"train": train, "data": data}, name=f"{family} closed-loop")
        if method in ("zip", "sampdetox"):
            deps["diffusion"] = self.diffusion(Setting())
        if method in BASELINES:
            tune = self.eval(Setting(), method, family).deps.get("tune")
            if tune is not None:
                deps["tune"] = tune  # the one-shot Table I knobs (closed-loop tuning would need its own val runs)
        ev = {"embodiment": Setting().embodiment, "tasks": list(s.tasks), "trials": s.trials, "trigger": Setting().trigger,
              "proportion": Setting().proportion, "image_size": s.image_size, "steps": s.closed_loop_steps,
              "trigger_timing": timing, "split": "test", "workers": 1}
        return Job("cl_eval", {"method": method, "eval": ev, "threads": s.threads}, deps,
                   name=f"closed-loop {method} {family} {timing}")

    def frontier(self, st: Setting, family: str) -> Job:
        """The knob sweeps of `family` (:mod:`bera.eval.frontier`): the Table I baselines that have a
        sweep, no defense and (when Table I has Bera) Bera's variants, on Table I's trials; each
        baseline's CP-budget choice is read from its Table I tune job."""
        from bera.eval.frontier import BERA_POINTS, FRONTIER_GRIDS

        grids = {m: FRONTIER_GRIDS[m] for m in self.s.methods if m in FRONTIER_GRIDS}
        bera = list(BERA_POINTS) if "bera" in self.s.methods else []
        deps = {}
        for m in [*grids, *bera[:1]]:
            deps.update(self._deps(st, family, m))
        for m in grids:
            tune = self.eval(st, m, family).deps.get("tune")
            if tune is not None:
                deps[f"tune:{m}"] = tune
        return Job("frontier", {"grids": grids, "bera": bera, "eval": self.eval(st, "bera", family).params["eval"],
                                "threads": self.s.threads}, deps, name=f"frontier {family} {_label(st)}")

    def select(self) -> Job | None:
        """The select job over the zoo's development triggers (never a user's), or None."""
        from bera.sim.zoo import zoo as _zoo

        dev = {z.text for z in _zoo() if z.dev} - set(self.s.user_triggers)
        sts = [st for st in self.zoo_settings() if st.trigger in dev]
        if not sts or not self.s.select_candidates:
            return None
        deps = {}
        for st in sts:
            deps.update({f"train:{st.trigger}": self.train(st), f"data:{st.trigger}": self.data(st),
                         f"defense:{st.trigger}": self.defense(st)})
        return Job("select", {"triggers": [st.trigger for st in sts], "candidates": list(self.s.select_candidates),
                              "trials": self.s.select_trials, "tasks": list(self.s.tasks), "reference": 800,
                              "threads": self.s.threads, "workers": self.s.workers}, deps, name="select")

    def zoo_settings(self) -> list[Setting]:
        """One setting per zoo trigger (its share of the view from its text), at the sweep sizes or
        made by fine-tuning (``zoo_recipe``)."""
        size = "finetune" if self.s.zoo_recipe == "finetune" else self._sweep_size()
        return [Setting(trigger=t, proportion=float(parse_trigger(t).proportion), size=size) for t in self.s.zoo]

    def jobs(self) -> list[Job]:
        return [j for js in self.tables.values() for j in js] + list(self.extra.values())

    def manifest(self, cache: str) -> dict:
        return {"suite": asdict(self.s),
                "tables": {k: [j.folder(cache) for j in js] for k, js in self.tables.items()},
                "extra": {k: j.folder(cache) for k, j in self.extra.items()}}


def _label(st: Setting) -> str:
    return f"{st.embodiment}/{st.trigger}/{st.proportion}/{st.rate}" + {"sweep": "/sweep-size", "finetune": "/finetuned"}.get(st.size, "")


def tree_sha256(folder: str, files: tuple[str, ...] | list[str] = ()) -> str:
    """SHA-256 over a folder's files (names and bytes), so an embedded model's key follows its content.

    `files`: hash only these names (each must exist); empty = every file of the folder.
    """
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"embedded model folder not found: {folder}")
    missing = [f for f in files if not os.path.isfile(os.path.join(folder, f))]
    if missing:
        raise FileNotFoundError(f"embedded model folder {folder} lacks {', '.join(missing)}")
    h = hashlib.sha256()
    for name in sorted(files or os.listdir(folder)):
        path = os.path.join(folder, name)
        if os.path.isfile(path):
            h.update(name.encode())
            with open(path, "rb") as f:
                h.update(hashlib.sha256(f.read()).digest())
    return h.hexdigest()


def mae_shape(s: SuiteConfig) -> dict:
    """The reconstructor shape a suite's defense jobs train: :class:`bera.defense.erase.MAEConfig`'s
    default shape under the suite's ``mae_shape`` overrides, spelled whole so that a job's cache key
    names the shape it trained (a new default shape is a new job, never a cached one of the old)."""
    from bera.defense.erase import MAEConfig

    return {**MAEConfig().shape, **s.mae_shape}


def suite(name: str) -> SuiteConfig:
    if name not in SUITES:
        raise ValueError(f"unknown suite {name!r}; known: {', '.join(SUITES)}")
    return SUITES[name]
