"""Sharing policies as a registry: one entry per kind, the only list of kinds there is.

An entry ties a ``kind`` (the spec's ``sharing[].kind``) to its parameters (a pydantic model),
its pure plan function ``plan(ctx, task, params) -> TaskPlan`` and the facts other code needs:

==============  ==============================================================================
reads_oracle    the plan reads true rewards of other tasks (a build without an oracle refuses it)
rescored        its rows are relabelled in rounds during training (``relabel rescore``)
round_columns   what a round rewrites: ``weight`` (CUDS/CDS: critic weights), ``reward`` (VICE)
round_input     what a round is made from: ``q`` (a critic or Q-values) or ``actions`` (a policy's)
needs_model     the plan trains a model during ``relabel build`` and saves it beside the build
objective       the trainer algorithm the policy means (``rce``: UDS data, RCE objective); None: any
name            the display name in tables (the paper's)
==============  ==============================================================================

A build records :meth:`PolicyKind.facts` per policy in its manifest, so ``train`` and
``inspect`` read them from the build and keep no lists of their own.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated, Any, TypeAlias, Union

from pydantic import Field

from relabel.learned import RewardPredictor, Vice, share_predicted, share_vice
from relabel.policies import (
    Context,
    NoSharing,
    PolicyModel,
    ShareAll,
    ShareCDS,
    ShareCUDS,
    ShareFiltered,
    ShareRCE,
    ShareUDS,
    TaskPlan,
    share_all,
    share_filtered,
    share_none,
    share_uds,
)


@dataclass(frozen=True)
class PolicyKind:
    """One sharing policy: its parameters, its plan function and its flags (module docstring)."""

    kind: str
    params: type[PolicyModel]
    plan: Callable[[Context, int, Any], TaskPlan]
    name: str
    reads_oracle: bool = False
    rescored: bool = False
    round_columns: tuple[str, ...] = ()
    round_input: str | None = None
    needs_model: bool = False
    objective: str | None = None

    def facts(self) -> dict[str, Any]:
        """What a manifest records about the policy (JSON-safe)."""
        return {
            "name": self.name, "reads_oracle": self.reads_oracle, "rescored": self.rescored,
            "round_columns": list(self.round_columns), "round_input": self.round_input,
            "needs_model": self.needs_model, "objective": self.objective,
        }  # fmt: skip


def _entries() -> list[PolicyKind]:
    # Round 0 of a rescored policy is its unweighted base; later rounds only relabel.
    critic = {"rescored": True, "round_columns": ("weight",), "round_input": "q"}
    return [
        PolicyKind("none", NoSharing, share_none, "No Sharing"),
        PolicyKind("all", ShareAll, share_all, "Sharing All", reads_oracle=True),
        PolicyKind("uds", ShareUDS, share_uds, "UDS"),
        PolicyKind("cds", ShareCDS, share_all, "CDS", reads_oracle=True, **critic),  # type: ignore[arg-type]
        PolicyKind("cuds", ShareCUDS, share_uds, "CUDS", **critic),  # type: ignore[arg-type]
        # An oracle diagnostic (Table 6): UDS with the shared rows filtered to a true success rate.
        PolicyKind("uds_filtered", ShareFiltered, share_filtered, "UDS (oracle-filtered)", reads_oracle=True),
        PolicyKind("reward_predictor", RewardPredictor, share_predicted, "Reward Predictor", needs_model=True),
        PolicyKind("vice", Vice, share_vice, "VICE", rescored=True, round_columns=("reward",), round_input="actions"),
        # RCE learns from success examples, not rewards: the data of UDS, trained with train/rce.py.
        PolicyKind("rce", ShareRCE, share_uds, "RCE", objective="rce"),
    ]


REGISTRY: dict[str, PolicyKind] = {p.kind: p for p in _entries()}
POLICY_KINDS: tuple[str, ...] = tuple(REGISTRY)

# The spec's ``sharing`` entries: a union of every registered parameters model, on ``kind``.
if TYPE_CHECKING:
    PolicyParams: TypeAlias = PolicyModel
else:
    PolicyParams = Annotated[Union[tuple(p.params for p in REGISTRY.values())], Field(discriminator="kind")]  # noqa: UP007


def policy_kind(kind: str) -> PolicyKind:
    """The registry entry of ``kind``.

    Raises:
        KeyError: no such policy (the message lists the known ones).
    """
    try:
        return REGISTRY[kind]
    except KeyError:
        raise KeyError(f"unknown policy {kind!r} (known: {', '.join(POLICY_KINDS)})") from None
