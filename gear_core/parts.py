"""Methods as compositions of named parts, each part behind one seam with a registry.

A method names one part of each kind:

- **sub-goal strategy** (``SUBGOAL_STRATEGIES``): ``task_goal`` commands the episode's
  goal itself (GCSL); ``proximity`` commands the candidate the distance model ranks
  closest to the goal (HuGE); ``proximity_reachable`` the closest among the candidates
  the reachability model says are reachable from where the robot is (GEAR).
- **reachability model** (``REACHABILITY_MODELS``): a density over (state, later state)
  pairs: ``tabular`` (counts on cells, ``gear_core.density``) or ``autoregressive``
  (``gear_core.ar_density``); ``none`` for methods without one. A method whose
  reachability is ``from_config`` takes the run's ``density.kind``.
- **distance model** (``DISTANCE_MODELS``): ``bradley_terry`` (the proximity model
  learnt from comparisons, ``gear_core.proximity``) or ``none``.
- **policy learner** (``POLICY_LEARNERS``): ``gcsl`` (hindsight relabelling) or ``ppo``
  (stable-baselines3's PPO on the round's own rollouts, ``gear_core.onpolicy``).
- **reward** (``REWARD_MODELS``), what a ``ppo`` learner maximises: ``proximity`` (minus
  the Bradley-Terry distance learnt from the comparisons: Human Preferences),
  ``classifier`` (VICE's success classifier, ``gear_core.vice``) or ``oracle_distance``
  (minus the env's oracle distance to the commanded goal: FBRL); ``none`` for ``gcsl``.

A reachability model is any object with

    add_streams(states, next_states, stream_ids, window) -> int   # window pairs added
    fit(rng) -> dict[str, float]                                  # a round's training
    reachable(state, candidates, threshold) -> np.ndarray         # bool mask
    summary() -> dict[str, float]                                 # logged each round
    to_bytes() -> bytes

and is registered with a ``ReachabilityPart``: its name, how to build one for an env
(``create(spec, density_config, seed)``; ``spec`` is anything with ``low``, ``high``,
``density_bins`` and ``periodic_dims``), how to load one from its bytes, and a
``check(spec, density_config)`` that refuses a configuration that cannot fit the env
before any work. ``tasks.train.train_density`` and ``infra.checkpoints`` work for any
registered part, so a new density is one module and one ``register_reachability`` call
(README, "Adding a part").
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Callable, Protocol

import numpy as np


class ReachabilityModel(Protocol):
    def add_streams(self, states: np.ndarray, next_states: np.ndarray, stream_ids: np.ndarray,
                    window: int) -> int: ...

    def fit(self, rng: np.random.Generator) -> dict[str, float]: ...

    def reachable(self, state: np.ndarray, candidates: np.ndarray, threshold: float) -> np.ndarray: ...

    def summary(self) -> dict[str, float]: ...

    def to_bytes(self) -> bytes: ...


@dataclass(frozen=True)
class ReachabilityPart:
    name: str
    create: Callable[[Any, Any, int], ReachabilityModel]
    load: Callable[[bytes], ReachabilityModel]
    check: Callable[[Any, Any], None] = lambda spec, config: None
    description: str = ""


@dataclass(frozen=True)
class Method:
    """A named composition of parts. ``reachability``: a registered reachability
    model's name, ``none``, or ``from_config`` (the run's ``density.kind``)."""

    name: str
    subgoals: str
    reachability: str
    distance: str
    learner: str = "gcsl"
    description: str = ""
    reward: str = "none"

    def reachability_kind(self, density_kind: str) -> str:
        return density_kind if self.reachability == "from_config" else self.reachability

    @property
    def uses_labels(self) -> bool:
        return self.distance != "none"

    @property
    def uses_density(self) -> bool:
        return self.reachability != "none"


REACHABILITY_MODELS: dict[str, ReachabilityPart] = {}
METHODS: dict[str, Method] = {}
SUBGOAL_STRATEGIES: dict[str, str] = {
    "task_goal": "command the episode's goal itself",
    "proximity": "the candidate the distance model ranks closest to the goal",
    "proximity_reachable": "the closest among the candidates reachable from the robot's state",
}
DISTANCE_MODELS: dict[str, str] = {"none": "no distance model", "bradley_terry": "proximity from comparisons"}
POLICY_LEARNERS: dict[str, str] = {"gcsl": "goal-conditioned supervised learning with hindsight relabelling",
                                   "ppo": "stable-baselines3's PPO, on-policy, on the round's own rollouts"}
REWARD_MODELS: dict[str, str] = {"none": "no reward (hindsight relabelling needs none)",
                                 "proximity": "minus the distance model's d(s', g) (Human Preferences)",
                                 "classifier": "log D(s', g) of a success classifier (VICE)",
                                 "oracle_distance": "minus the env's oracle distance to the goal (FBRL)"}


def register_reachability(part: ReachabilityPart) -> ReachabilityPart:
    """Adds (or replaces) a reachability model under ``part.name``."""
    if not part.name or not part.name.replace("_", "").replace("-", "").isalnum() or part.name in ("none", "from_config"):
        raise ValueError(f"a reachability part needs a plain name other than 'none' and 'from_config', got {part.name!r}")
    REACHABILITY_MODELS[part.name] = part
    return part


def _lookup(registry: dict, name: str, what: str, accepted: list[str]):
    try:
        return registry[name]
    except KeyError:
        raise ValueError(f"unknown {what} {name!r}; accepted: {', '.join(accepted)}") from None


def reachability_part(name: str) -> ReachabilityPart:
    return _lookup(REACHABILITY_MODELS, name, "density.kind", sorted(REACHABILITY_MODELS))


def register_method(method: Method) -> Method:
    """Adds (or replaces) a named method; every part it names must be known."""
    for what, value, known in (("sub-goal strategy", method.subgoals, SUBGOAL_STRATEGIES),
                               ("distance model", method.distance, DISTANCE_MODELS),
                               ("policy learner", method.learner, POLICY_LEARNERS),
                               ("reward", method.reward, REWARD_MODELS)):
        if value not in known:
            raise ValueError(f"method {method.name!r}: unknown {what} {value!r}; accepted: {', '.join(known)}")
    if method.reachability not in ("none", "from_config"):
        reachability_part(method.reachability)
    if (method.subgoals == "proximity_reachable") != method.uses_density:
        raise ValueError(f"method {method.name!r}: the sub-goal strategy 'proximity_reachable' needs a reachability "
                         f"model and only it uses one (got reachability={method.reachability!r})")
    if method.subgoals != "task_goal" and not method.uses_labels:
        raise ValueError(f"method {method.name!r}: the sub-goal strategy {method.subgoals!r} needs a distance model")
    if (method.learner == "ppo") == (method.reward == "none"):
        raise ValueError(f"method {method.name!r}: the learner 'ppo' needs a reward and only it uses one "
                         f"(got learner={method.learner!r}, reward={method.reward!r})")
    if method.reward == "proximity" and method.distance != "bradley_terry":
        raise ValueError(f"method {method.name!r}: the reward 'proximity' needs the distance model 'bradley_terry'")
    METHODS[method.name] = method
    return method


def method(name: str) -> Method:
    return _lookup(METHODS, name, "method", list(METHODS))


# ---- the built-in parts -------------------------------------------------------------------------
def _env_bins(spec, config) -> tuple[int, ...]:
    return tuple(config.bins) or tuple(getattr(spec, "density_bins", ()) or ())


def _check_tabular(spec, config) -> None:
    d = len(spec.low)
    bins = _env_bins(spec, config)
    if not bins:
        raise ValueError(f"density.kind='tabular' needs cells for the {d}-D state, and the env gives no density_bins: "
                         f"set density.bins (one count per dimension) or density.kind=autoregressive")
    if len(bins) != d:
        raise ValueError(f"density.bins {bins} must give one count per state dimension ({d}), or be empty for the env's own")


def _create_tabular(spec, config, seed: int):
    from gear_core.density import TabularDensity

    return TabularDensity(spec.low, spec.high, _env_bins(spec, config))


def _load_tabular(data: bytes):
    from gear_core.density import TabularDensity

    return TabularDensity.from_bytes(data)


def _ar_config(spec, config):
    """The autoregressive settings with its cells: given, or the env's ``density_bins``."""
    ar = config.autoregressive
    if ar.bins is not None:
        return ar
    bins = tuple(getattr(spec, "density_bins", ()) or ())
    if not bins:
        raise ValueError(f"density.kind='autoregressive' needs cells for the {len(spec.low)}-D state, and the env "
                         "gives no density_bins: set density.autoregressive.bins (one integer, or one per dimension)")
    return replace(ar, bins=bins)


def _check_autoregressive(spec, config) -> None:
    _ar_config(spec, config).bins_for(len(spec.low))  # one int, or one count per dimension


def _create_autoregressive(spec, config, seed: int):
    from gear_core.ar_density import AutoregressiveDensity

    return AutoregressiveDensity(spec.low, spec.high, _ar_config(spec, config), seed,
                                 periodic_dims=tuple(getattr(spec, "periodic_dims", ()) or ()))


def _load_autoregressive(data: bytes):
    from gear_core.ar_density import AutoregressiveDensity

    return AutoregressiveDensity.from_bytes(data)


register_reachability(ReachabilityPart("tabular", _create_tabular, _load_tabular, _check_tabular,
                                       "window-pair counts on the env's cells (density.bins)"))
register_reachability(ReachabilityPart("autoregressive", _create_autoregressive, _load_autoregressive,
                                       _check_autoregressive,
                                       "a chain of categoricals over the cells, fitted by maximum likelihood "
                                       "(density.autoregressive)"))
register_method(Method("gear", "proximity_reachable", "from_config", "bradley_terry",
                       description="GEAR: proximity among the reachable candidates (density.kind, tabular by default)"))
register_method(Method("gear-ar", "proximity_reachable", "autoregressive", "bradley_terry",
                       description="GEAR with the autoregressive density (the paper's Kitchen variant)"))
register_method(Method("huge", "proximity", "none", "bradley_terry", description="HuGE: proximity only"))
register_method(Method("gcsl", "task_goal", "none", "none", description="GCSL: the task goal commanded directly"))
register_method(Method("human-preferences", "task_goal", "none", "bradley_terry", learner="ppo", reward="proximity",
                       description="Human Preferences (Christiano et al. 2017): PPO on minus the distance model "
                                   "learnt from the same comparisons"))
register_method(Method("vice", "task_goal", "none", "none", learner="ppo", reward="classifier",
                       description="VICE: PPO on a success classifier's log D(s, g), goal examples as positives"))
register_method(Method("fbrl", "task_goal", "none", "none", learner="ppo", reward="oracle_distance",
                       description="FBRL: forward-backward PPO on the env's dense reward (minus the oracle distance)"))
