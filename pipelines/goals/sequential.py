"""Sequential gaze model (Aronson et al., eqs. 3–4): one categorical HMM per goal.

Training: each trial's labelled fixations become a duration-expanded symbol sequence (each label
repeated N(d) = clamp(⌊d/Δt⌋, 1, N_max) times; defaults n = 3 states, Δt = 250 ms, N_max = 3); the
sequences of the trials with goal g_k train HMM_k. Inference:
p(g_k | ℓ_0..T) ∝ prior_k · exp(log p(ℓ_0..T; HMM_k)).

Online, the K HMMs run as one :class:`~gazeserve.pipelines.goals.forward.ForwardBank`: one fixation
costs one batched forward step whatever its repeat count, never a re-score of the history.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from gazeserve.pipelines.goals import model_file
from gazeserve.pipelines.goals.base import FixationEvidence, GoalEstimator, OnlineFixationModel
from gazeserve.pipelines.goals.forward import EMISSION_FLOOR, ForwardBank
from gazeserve.pipelines.goals.hmm_fit import FittedHMM, fit_hmm
from gazeserve.pipelines.goals.labels import LabelAlphabet, expand, repeats
from gazeserve.pipelines.goals.records import TrialRecord
from gazeserve.pipelines.goals.runner import GoalModelComponent, GoalModelConfig

from gazeserve import topics


def trial_symbols(trial: TrialRecord, alphabet: LabelAlphabet) -> tuple[np.ndarray, np.ndarray]:
    """(symbols, durations_ms) of a trial's fixations in ``alphabet``."""
    sym = np.array([alphabet.symbol(f.group, f.goal) for f in trial.fixations], dtype=np.int64)
    dur = np.array([f.duration_ms for f in trial.fixations], dtype=float)
    return sym, dur


def common_goals(trials: Sequence[TrialRecord]) -> tuple[str, ...]:
    """The goal ids every trial shares, in the first trial's order; error when they differ."""
    if not trials:
        raise ValueError("no training trials")
    goals = trials[0].goal_ids
    for t in trials:
        if sorted(t.goal_ids) != sorted(goals):
            raise ValueError(
                f"per-goal HMMs need one goal set; trial {t.trial_id} has {t.goal_ids}, "
                f"trial {trials[0].trial_id} has {goals} (use the one-vs-rest model)"
            )
    return goals


class HMMBankOnline(OnlineFixationModel):
    """Online scoring of K HMMs over duration-expanded fixations (shared by the HMM models)."""

    def __init__(
        self,
        goals: Sequence[str],
        bank: ForwardBank,
        alphabet: LabelAlphabet,
        dt_ms: float,
        n_max: int,
        prior: dict[str, float] | None = None,
    ) -> None:
        super().__init__(goals, prior)
        self.bank = bank
        self.alphabet = alphabet
        self.dt_ms = dt_ms
        self.n_max = n_max

    def symbols(self, obs: FixationEvidence) -> np.ndarray | int:
        return self.alphabet.symbol(obs.group, obs.goal)

    def _key(self, obs: FixationEvidence) -> Any:
        return (obs.group, obs.goal, repeats(obs.duration_ms, self.dt_ms, self.n_max))

    def _scores(self) -> np.ndarray:
        return self.bank.loglik

    def _peek(self, obs: FixationEvidence) -> np.ndarray:
        return self.bank.peek(self.symbols(obs), repeats(obs.duration_ms, self.dt_ms, self.n_max))

    def _commit(self, obs: FixationEvidence) -> np.ndarray:
        return self.bank.push(self.symbols(obs), repeats(obs.duration_ms, self.dt_ms, self.n_max))

    def reset(self) -> None:
        super().reset()
        self.bank.reset()


class SequentialHMMEstimator(GoalEstimator):
    """One CategoricalHMM per goal on duration-expanded label sequences (eqs. 3–4)."""

    MODEL = "sequential-hmm"

    def __init__(
        self,
        n_states: int = 3,
        dt_ms: float = 250.0,
        n_max: int = 3,
        n_iter: int = 100,
        tol: float = 1e-2,
        n_init: int = 2,
        emission_floor: float = EMISSION_FLOOR,
        prior: dict[str, float] | None = None,
        random_state: int = 0,
    ) -> None:
        self.n_states = n_states
        self.dt_ms = dt_ms
        self.n_max = n_max
        self.n_iter = n_iter
        self.tol = tol
        self.n_init = n_init
        self.emission_floor = emission_floor
        self.prior = prior
        self.random_state = random_state

    def fit(self, trials: Sequence[TrialRecord]) -> SequentialHMMEstimator:
        self.goals_ = common_goals(trials)
        self.alphabet_ = LabelAlphabet(self.goals_)
        self.hmms_: list[FittedHMM] = []
        for k, g in enumerate(self.goals_):
            seqs = [expand(*trial_symbols(t, self.alphabet_), self.dt_ms, self.n_max) for t in trials if t.goal == g]
            seqs = [s for s in seqs if len(s)]
            if not seqs:
                raise ValueError(f"no training trial with fixations has goal {g!r}")
            self.hmms_.append(
                fit_hmm(
                    seqs,
                    self.n_states,
                    self.alphabet_.n_features,
                    n_iter=self.n_iter,
                    tol=self.tol,
                    n_init=self.n_init,
                    random_state=self.random_state + 100 * k,
                    emission_floor=self.emission_floor,
                    what=f"HMM for goal {g!r}",
                )
            )
        self.converged_ = [h.converged for h in self.hmms_]
        self.n_trials_ = len(trials)
        return self

    def _check_fitted(self) -> None:
        if not hasattr(self, "hmms_"):
            raise RuntimeError("SequentialHMMEstimator is not fitted: call fit() or load a model file")

    def online(self, goals: Sequence[str]) -> HMMBankOnline:
        self._check_fitted()
        model_file.check_goals(self.goals_, goals, source=f"{self.MODEL} model")
        order = [self.goals_.index(g) for g in goals]  # serve the scene's goal order
        hs = [self.hmms_[i] for i in order]
        bank = ForwardBank(
            np.stack([h.startprob for h in hs]),
            np.stack([h.transmat for h in hs]),
            np.stack([h.emissionprob for h in hs]),
            max_repeat=self.n_max,
        )
        return HMMBankOnline(goals, bank, self.alphabet_, self.dt_ms, self.n_max, self.prior)

    def score_samples_hmmlearn(self, trial: TrialRecord) -> np.ndarray:
        """Log-likelihood of the whole trial under each HMM via hmmlearn (reference / bench)."""
        self._check_fitted()
        x = expand(*trial_symbols(trial, self.alphabet_), self.dt_ms, self.n_max)
        return np.array([h.to_hmmlearn().score(x[:, None]) for h in self.hmms_])

    # --- model file ----------------------------------------------------------------------------
    def to_model_file(self, **training: Any) -> model_file.ModelFile:
        self._check_fitted()
        return model_file.ModelFile(
            model=self.MODEL,
            goals=list(self.goals_),
            alphabet=list(self.alphabet_.symbols),
            params={
                "n_states": self.n_states,
                "dt_ms": self.dt_ms,
                "n_max": self.n_max,
                "emission_floor": self.emission_floor,
            },
            hmms=[h.to_dict() for h in self.hmms_],
            training={"n_trials": self.n_trials_, **training},
        )

    def save(self, path: str | Path, **training: Any) -> Path:
        return model_file.save(path, self.to_model_file(**training))

    @classmethod
    def from_model_file(cls, mf: model_file.ModelFile, prior: dict[str, float] | None = None) -> SequentialHMMEstimator:
        if mf.model != cls.MODEL:
            raise model_file.ModelFileError(f"model file holds a {mf.model!r} model, expected {cls.MODEL!r}")
        p = mf.params
        est = cls(
            n_states=int(p.get("n_states", 3)),
            dt_ms=float(p.get("dt_ms", 250.0)),
            n_max=int(p.get("n_max", 3)),
            prior=prior,
        )
        est.goals_ = tuple(mf.goals)
        est.alphabet_ = LabelAlphabet(est.goals_)
        if list(est.alphabet_.symbols) != mf.alphabet:
            raise model_file.ModelFileError(f"alphabet {mf.alphabet} does not match goals {mf.goals}")
        est.hmms_ = [FittedHMM.from_dict(h) for h in mf.hmms]
        est.converged_ = [h.converged for h in est.hmms_]
        est.n_trials_ = int(mf.training.get("n_trials", 0))
        return est

    @classmethod
    def load(cls, path: str | Path, prior: dict[str, float] | None = None) -> SequentialHMMEstimator:
        return cls.from_model_file(model_file.load(path), prior)


class SequentialConfig(GoalModelConfig):
    model_name: str = "hmm"
    device: str = "*"
    #: path of a model file written by ``gazeserve train`` (model ``sequential-hmm``)
    model_path: str


class SequentialHMMGoalModel(GoalModelComponent):
    """Goal probabilities from per-goal HMMs over labelled fixations (Aronson et al. eqs. 3–4)."""

    Config = SequentialConfig
    summary = "goal probabilities from one HMM per goal over duration-expanded labelled fixations"
    config: SequentialConfig

    def __init__(self, config: SequentialConfig | None = None) -> None:
        super().__init__(config)
        # Load at construction so a bad path or file fails the rig at start, naming the file.
        self.estimator = SequentialHMMEstimator.load(self.config.model_path, prior=self.config.prior)

    def make_online(self, goals: Sequence[str]) -> HMMBankOnline:
        return self.estimator.online(goals)

    def evidence_topics(self) -> list[topics.Topic[Any]]:
        return [topics.labeled_fixation(self.config.device)]
