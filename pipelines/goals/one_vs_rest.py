"""One-vs-rest gaze HMM (Aronson et al., section VII-E).

A single HMM is trained on every trial with the labels relabelled: the trial's true goal becomes
``target``, every other goal ``other`` (``none``/``robot``/``tool`` stay). To score a new sequence
it is relabelled once per candidate goal (that candidate as ``target``) and each relabelled
sequence is scored under the one HMM; p(g_k) ∝ prior_k · exp(score_k). Since the model never sees a
goal's identity, the scene may hold any number of goals without retraining.

Online the K relabelled sequences are K rows of one forward bank over the same HMM: a fixation on
goal j is ``target`` in row j and ``other`` in the rest.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from gazeserve.pipelines.goals import model_file
from gazeserve.pipelines.goals.base import FixationEvidence, GoalEstimator
from gazeserve.pipelines.goals.forward import EMISSION_FLOOR, ForwardBank
from gazeserve.pipelines.goals.hmm_fit import FittedHMM, fit_hmm
from gazeserve.pipelines.goals.labels import BASE_GROUPS, OTHER, OVR_SYMBOLS, TARGET, LabelAlphabet, expand
from gazeserve.pipelines.goals.records import TrialRecord
from gazeserve.pipelines.goals.runner import GoalModelComponent, GoalModelConfig
from gazeserve.pipelines.goals.sequential import HMMBankOnline, trial_symbols

from gazeserve import topics


def ovr_sequence(trial: TrialRecord, target: str, dt_ms: float, n_max: int) -> np.ndarray:
    """The duration-expanded target/other sequence of ``trial`` with ``target`` as the candidate."""
    alphabet = LabelAlphabet(trial.goal_ids)
    sym, dur = trial_symbols(trial, alphabet)
    out = sym.copy()
    out[sym >= len(BASE_GROUPS)] = OTHER
    out[sym == alphabet.symbol(f"goal:{target}")] = TARGET
    return expand(out, dur, dt_ms, n_max)


class OneVsRestOnline(HMMBankOnline):
    """K candidate rows of one HMM; a goal fixation is ``target`` in its own row only."""

    def __init__(self, goals: Sequence[str], hmm: FittedHMM, dt_ms: float, n_max: int, prior=None) -> None:
        k = len(goals)
        bank = ForwardBank(
            np.tile(hmm.startprob, (k, 1)),
            np.tile(hmm.transmat, (k, 1, 1)),
            np.tile(hmm.emissionprob, (k, 1, 1)),
            max_repeat=n_max,
        )
        super().__init__(goals, bank, LabelAlphabet(goals), dt_ms, n_max, prior)
        # per label symbol: the symbol each candidate row sees
        self._rows = np.empty((self.alphabet.n_features, k), dtype=np.int64)
        for s in range(self.alphabet.n_features):
            j = self.alphabet.goal_index(s)
            if j is None:
                self._rows[s] = s
            else:
                self._rows[s] = OTHER
                self._rows[s, j] = TARGET

    def symbols(self, obs: FixationEvidence) -> np.ndarray:
        return self._rows[self.alphabet.symbol(obs.group, obs.goal)]


class OneVsRestHMMEstimator(GoalEstimator):
    """One HMM over target/other-relabelled sequences, scored once per candidate goal."""

    MODEL = "one-vs-rest-hmm"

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

    def fit(self, trials: Sequence[TrialRecord]) -> OneVsRestHMMEstimator:
        seqs = [ovr_sequence(t, t.goal, self.dt_ms, self.n_max) for t in trials]
        self.hmm_ = fit_hmm(
            seqs,
            self.n_states,
            len(OVR_SYMBOLS),
            n_iter=self.n_iter,
            tol=self.tol,
            n_init=self.n_init,
            random_state=self.random_state,
            emission_floor=self.emission_floor,
            what="one-vs-rest HMM",
        )
        self.converged_ = self.hmm_.converged
        self.goals_ = sorted({g for t in trials for g in t.goal_ids})
        self.n_trials_ = len(trials)
        return self

    def online(self, goals: Sequence[str]) -> OneVsRestOnline:
        if not hasattr(self, "hmm_"):
            raise RuntimeError("OneVsRestHMMEstimator is not fitted: call fit() or load a model file")
        return OneVsRestOnline(goals, self.hmm_, self.dt_ms, self.n_max, self.prior)

    def to_model_file(self, **training: Any) -> model_file.ModelFile:
        return model_file.ModelFile(
            model=self.MODEL,
            goals=list(self.goals_),
            alphabet=list(OVR_SYMBOLS),
            params={
                "n_states": self.n_states,
                "dt_ms": self.dt_ms,
                "n_max": self.n_max,
                "emission_floor": self.emission_floor,
            },
            hmms=[self.hmm_.to_dict()],
            training={"n_trials": self.n_trials_, **training},
        )

    def save(self, path: str | Path, **training: Any) -> Path:
        return model_file.save(path, self.to_model_file(**training))

    @classmethod
    def from_model_file(cls, mf: model_file.ModelFile, prior: dict[str, float] | None = None) -> OneVsRestHMMEstimator:
        if mf.model != cls.MODEL:
            raise model_file.ModelFileError(f"model file holds a {mf.model!r} model, expected {cls.MODEL!r}")
        if mf.alphabet != list(OVR_SYMBOLS) or len(mf.hmms) != 1:
            raise model_file.ModelFileError(f"one-vs-rest file needs alphabet {list(OVR_SYMBOLS)} and one HMM")
        p = mf.params
        est = cls(
            n_states=int(p.get("n_states", 3)),
            dt_ms=float(p.get("dt_ms", 250.0)),
            n_max=int(p.get("n_max", 3)),
            prior=prior,
        )
        est.hmm_ = FittedHMM.from_dict(mf.hmms[0])
        est.converged_ = est.hmm_.converged
        est.goals_ = list(mf.goals)
        est.n_trials_ = int(mf.training.get("n_trials", 0))
        return est

    @classmethod
    def load(cls, path: str | Path, prior: dict[str, float] | None = None) -> OneVsRestHMMEstimator:
        return cls.from_model_file(model_file.load(path), prior)


class OneVsRestConfig(GoalModelConfig):
    model_name: str = "ovr-hmm"
    device: str = "*"
    #: path of a model file written by ``gazeserve train`` (model ``one-vs-rest-hmm``); None trains
    #: one at start on the built-in simulated HARMONIC-like set (a demo default: it has never seen
    #: your operators — train on your own recordings for real use)
    model_path: str | None = None


class OneVsRestGoalModel(GoalModelComponent):
    """Goal probabilities from one target/other HMM scored per candidate (any number of goals)."""

    Config = OneVsRestConfig
    summary = "goal probabilities from a single one-vs-rest gaze HMM; works for any goal set"
    config: OneVsRestConfig

    def __init__(self, config: OneVsRestConfig | None = None) -> None:
        super().__init__(config)
        if self.config.model_path is None:
            from gazeserve.sim.harmonic_like import generate

            self.estimator = OneVsRestHMMEstimator(prior=self.config.prior, n_init=1).fit(generate())
        else:
            self.estimator = OneVsRestHMMEstimator.load(self.config.model_path, prior=self.config.prior)

    def make_online(self, goals: Sequence[str]) -> OneVsRestOnline:
        return self.estimator.online(goals)

    def evidence_topics(self) -> list[topics.Topic[Any]]:
        return [topics.labeled_fixation(self.config.device)]
