"""The build contract: ``manifest.json`` and the round records, as one typed model.

``relabel build`` writes the manifest, ``relabel rescore`` its round records (in the manifest or a
run's ``rounds.json``), and every reader (``relabel`` and ``train``) reads them through this
module: :func:`read_manifest` validates the whole file against :class:`Manifest` (fields, types
and the rules between them, e.g. ``tasks`` in the order of every policy's files) and refuses
anything else with one line naming the first bad field. The policy facts
(:class:`PolicyFacts`) and the sharing parameters (the spec's own models,
:func:`sharing_params`) come out typed, so a ``percentile`` is a float from the spec file to the
weights. A manifest of another ``format_version`` is refused: rebuild the folder.

Records keep the order of their keys and write only the fields they were given, so a manifest
read and written again is the same JSON.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, model_serializer, model_validator

from relabel.errors import OutputError
from relabel.registry import PolicyModel, PolicyParams, policy_kind
from relabel.writers import write_json

FORMAT_VERSION = 2
MANIFEST = "manifest.json"
ROUNDS_FILE = "rounds.json"
REBUILD = "rebuild the folder"
RECORDS = "not a list of round records (each with a round >= 1 and task summaries)"

Count = Annotated[int, Field(ge=0)]
Positive = Annotated[int, Field(gt=0)]


class Record(BaseModel):
    """A record of the contract: strict types, no unknown fields, dumped in the keys' own order."""

    model_config = ConfigDict(strict=True, extra="forbid")
    _keys: list[str] = PrivateAttr(default_factory=list)

    @model_validator(mode="wrap")
    @classmethod
    def _remember_order(cls, data: Any, handler: Any) -> Any:
        record = handler(data)
        if isinstance(data, dict):
            record._keys = list(data)
        return record

    @model_serializer(mode="wrap")
    def _in_written_order(self, handler: Any) -> dict[str, Any]:
        data = handler(self)
        return {**{k: data[k] for k in self._keys if k in data}, **data}

    def dump(self) -> dict[str, Any]:
        """The JSON-safe dict this record was read from (only the fields it was given)."""
        return self.model_dump(mode="json", exclude_unset=True)


class FileIdentity(Record):
    """What identifies a written file: its size, its rows (Parquet files) and a content hash."""

    bytes: Count
    sha256: str
    rows: Count | None = None


class RoundFileIdentity(FileIdentity):
    """A round file's identity, plus the content hash of the task file it scored (its rows)."""

    task_sha256: str


class RoundRecord(Record):
    """One rescoring round: where its Q-values (or actions) came from, per-task summaries and the
    identity of its files (``<task>.parquet`` relative to the round folder)."""

    round: Annotated[int, Field(ge=1)]
    steps: int | None = None
    build_id: str | None = None
    critic: str | None = None
    critic_step: int | None = None
    q_values: str | None = None
    actions: str | None = None
    tasks: dict[str, dict[str, Any]] = {}
    file_identity: dict[str, RoundFileIdentity] | None = None

    def tau_ema(self, task: str) -> float | None:
        """The tau running average the round ended with for ``task`` (None: not recorded)."""
        ema = self.tasks.get(task, {}).get("tau_ema")
        if isinstance(ema, bool) or not isinstance(ema, int | float) or ema != ema or abs(ema) == float("inf"):
            return None
        return float(ema)


class PolicyFacts(Record):
    """What a build says about a policy (:mod:`relabel.registry`), so readers keep no lists."""

    name: str
    reads_oracle: bool
    rescored: bool
    round_columns: list[Literal["weight", "reward"]]
    round_input: Literal["q", "actions"] | None
    needs_model: bool
    objective: str | None


class TaskStats(Record):
    """A (policy, task)'s statistics; a learned reward adds how its predictions match the oracle."""

    model_config = ConfigDict(extra="allow")

    rows_own: Count
    rows_shared: Count
    rows_unlabeled: Count | None = None
    reward_sum_own: float
    reward_sum_shared: float
    reward_min: float | None = None
    oracle_success_shared: float | None = None


class PolicyFiles(Record):
    """A policy's files, relative to OUT (``minari``: dataset folders, wherever their root is)."""

    parquet: dict[str, str]
    classifiers: dict[str, str] | None = None
    minari: dict[str, str] | None = None
    hdf5: str | None = None


class PolicyEntry(Record):
    kind: str
    facts: PolicyFacts
    tasks: dict[str, TaskStats]
    files: PolicyFiles
    rounds: list[RoundRecord] = []


class Transitions(Record):
    """A views build's transitions: shard ``k`` holds source rows ``k * shard_rows`` on."""

    dir: str
    shard_rows: Positive
    rows: Positive
    shards: Annotated[list[str], Field(min_length=1)]


class SpecTask(Record):
    model_config = ConfigDict(extra="allow", strict=False)

    name: str


class BuildSpec(Record):
    """The validated spec the build was made from; what readers use of it is typed."""

    model_config = ConfigDict(extra="allow", strict=False)

    name: str
    tasks: list[SpecTask]
    sharing: list[PolicyParams]


class Manifest(Record):
    """``OUT/manifest.json``: written last by a build, so a folder with one is complete."""

    format_version: Literal[2]
    tool_version: str
    spec_hash: str
    source_fingerprint: str
    spec_path: str
    spec: BuildSpec
    obs_dim: Positive
    act_dim: Positive
    tasks: Annotated[list[str], Field(min_length=1)]
    source_rows: Count
    source_data: dict[str, Any]
    oracle: bool
    build_id: Annotated[str, Field(min_length=1)]
    policies: dict[str, PolicyEntry]
    layout: str = "copies"
    transitions: dict[str, Any] | None = None
    file_identity: dict[str, FileIdentity]

    @model_validator(mode="after")
    def _consistent(self) -> Manifest:
        """The rules between fields: a task's index is its one-hot, its critic input and its rows'
        ``source_task``, so every list of tasks has one order; every file a reader uses has an
        identity; no file is read as the rows of two tasks."""
        if self.layout not in ("copies", "views"):
            raise ContractError("layout", f"{self.layout!r}, expected copies or views")
        views = self._transitions() if self.layout == "views" else None
        listed: set[str] = set()
        for kind, entry in self.policies.items():
            self._check_files(kind, entry, listed)
        if views is not None:  # the shards hold every source row the labels point into
            held = sum(self.file_identity[rel].rows or 0 for rel in views.shards)
            if held != views.rows:
                raise ContractError("transitions", f"rows {views.rows}, its shards hold {held}")
        orders = {"spec.tasks": [t.name for t in self.spec.tasks]}
        for kind, entry in self.policies.items():
            orders[f"policies.{kind}.files.parquet"] = list(entry.files.parquet)
            orders[f"policies.{kind}.tasks"] = list(entry.tasks)
        for where, order in orders.items():
            if order != self.tasks:
                raise ContractError("tasks", f"{self.tasks} are not in the order of {where} ({order})")
        return self

    def _check_files(self, kind: str, entry: PolicyEntry, listed: set[str]) -> None:
        """A task file per task, each with an identity (the shards too), none listed twice."""
        for task in self.tasks:
            if task not in entry.files.parquet:
                raise ContractError(f"policies.{kind}.files.parquet.{task}", "missing")
        for rel in [*entry.files.parquet.values(), *self.shard_paths()]:
            if rel not in self.file_identity:
                raise ContractError("file_identity", f"no entry for {rel}")
        for rel in entry.files.parquet.values():
            if rel in listed:  # one file read as the rows of two tasks
                raise ContractError(f"policies.{kind}.files.parquet", f"{rel} is listed twice")
            listed.add(rel)

    def _transitions(self) -> Transitions:
        """A views build's transitions entry: ``shard_rows`` rows in each shard but the last."""
        try:
            entry = Transitions.model_validate(self.transitions)
        except ValidationError:
            raise ContractError("transitions", "a views build needs {shards: [paths], shard_rows, rows}") from None
        n, size = len(entry.shards), entry.shard_rows
        if not (n - 1) * size < entry.rows <= n * size:
            raise ContractError("transitions", f"{n} shards of {size} rows cannot hold {entry.rows} rows")
        return entry

    def shard_paths(self) -> list[str]:
        """Transitions shards (relative to OUT) of a views build; empty for copies."""
        shards = (self.transitions or {}).get("shards") if self.layout == "views" else None
        return list(shards) if isinstance(shards, list) else []


class ContractError(ValueError):
    """A rule between fields that a record breaks, with the field it names."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field
        self.message = message


def _first_problem(exc: ValidationError) -> tuple[tuple[Any, ...], str]:
    """The location and message of the first error, as one short phrase."""
    err = exc.errors()[0]
    cause = err.get("ctx", {}).get("error")
    if isinstance(cause, ContractError):
        return tuple(cause.field.split(".")), cause.message
    loc = tuple(err["loc"])
    if err["type"] == "missing":
        return loc, "missing"
    return loc, str(err["msg"]).removeprefix("Value error, ").replace("Input should be", "should be", 1)


def _where(loc: tuple[Any, ...]) -> str:
    return ".".join(str(p) for p in loc)


# --- reading and writing -----------------------------------------------------------------------


def parse_manifest(data: Any, path: Path) -> Manifest:
    """Validate a parsed ``manifest.json``; OutputError (one line, ``path: field: problem``)."""
    if not isinstance(data, dict):
        raise OutputError(f"{path}: expected a JSON object, got {type(data).__name__}")
    version = data.get("format_version")
    if version != FORMAT_VERSION:
        raise OutputError(f"{path}: format_version {version!r}, this tool reads {FORMAT_VERSION}; {REBUILD}")
    try:
        return Manifest.model_validate(data)
    except RecursionError:
        raise OutputError(f"{path}: nested too deeply to be a manifest; {REBUILD}") from None
    except ValidationError as exc:
        loc, message = _first_problem(exc)
        if len(loc) > 2 and loc[0] == "policies" and loc[2] == "rounds":
            raise OutputError(_record_problem(path, data, loc, message)) from None
        if len(loc) > 2 and loc[0] == "file_identity":  # name the file, then what is wrong with it
            loc, message = loc[:2], f"expected {{bytes, rows, sha256}} ({_where(loc[2:])}: {message})"
        text = f"{path}: {_where(loc)}: {message}" if loc else f"{path}: {message}"
        raise OutputError(text if text.endswith(REBUILD) else f"{text}; {REBUILD}") from None


def read_manifest(out: str | Path) -> Manifest:
    """Load and validate ``OUT/manifest.json``.

    Raises:
        OutputError: the folder or manifest is missing (an incomplete build), the manifest is
            not valid JSON, of another format version, or breaks the contract.
    """
    out = Path(out)
    path = out / MANIFEST
    if not out.is_dir():
        raise OutputError(f"{out}: no such build folder")
    if not path.is_file():
        raise OutputError(f"{out}: no {MANIFEST}: the build is missing or did not complete")
    try:
        data = json.loads(path.read_bytes())
    except (OSError, ValueError, RecursionError) as exc:
        raise OutputError(f"{path}: not valid JSON ({exc})") from None
    return parse_manifest(data, path)


def write_manifest(out: Path, manifest: dict[str, Any] | Manifest) -> dict[str, Any]:
    """Validate ``manifest`` against the contract and write it as ``OUT/manifest.json``; returns
    what was written. A manifest that breaks the contract is a bug: it raises, nothing is written."""
    model = manifest if isinstance(manifest, Manifest) else parse_manifest(manifest, out / MANIFEST)
    data = model.dump()
    write_json(out / MANIFEST, data)
    return data


def parse_rounds(data: Any, where: Path) -> list[RoundRecord]:
    """Round records (a run's ``rounds.json`` or a manifest's list); OutputError if they are not."""
    if not isinstance(data, list):
        raise OutputError(f"{where}: {RECORDS}")
    records = []
    for i, raw in enumerate(data):
        try:
            records.append(RoundRecord.model_validate(raw))
        except ValidationError as exc:
            loc, message = _first_problem(exc)
            raise OutputError(_record_problem(where, data, (i, *loc), message)) from None
    return records


def _record_problem(where: Path, data: Any, loc: tuple[Any, ...], message: str) -> str:
    """A bad round record: its file identities name the round file, anything else the records."""
    if len(loc) > 3 and loc[0] == "policies":  # policies.<kind>.rounds.<i>...
        kind, loc = loc[1], loc[3:]
        raw = data["policies"][kind]["rounds"][loc[0]]
        folder = where.parent / str(kind) / "rounds"
    else:
        raw = data[loc[0]]
        folder = where.parent
    k = raw.get("round") if isinstance(raw, dict) else None
    if len(loc) > 2 and loc[1] == "file_identity" and isinstance(k, int) and not isinstance(k, bool) and k >= 1:
        return (f"{folder / str(k) / str(loc[2])}: round {k}'s record records no identity (bytes, sha256) "
                f"for it ({_where(loc[3:]) or 'entry'}: {message}); rescore again")
    return f"{where}: {RECORDS}"


def read_rounds_file(rounds_dir: Path) -> list[RoundRecord]:
    """The records of a run's rounds folder (none when it has no ``rounds.json`` yet)."""
    path = rounds_dir / ROUNDS_FILE
    if not path.exists():
        return []
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise OutputError(f"{path}: not valid JSON ({exc})") from None
    return parse_rounds(data, path)


def write_rounds_file(rounds_dir: Path, records: list[RoundRecord]) -> None:
    write_json(rounds_dir / ROUNDS_FILE, [r.dump() for r in records])


def newest_round(records: list[RoundRecord] | list[dict[str, Any]]) -> int:
    """The highest recorded round; 0 (the build's own weights) when there is none."""
    return max((r.round if isinstance(r, RoundRecord) else int(r["round"]) for r in records), default=0)


# --- typed views of a manifest dict ------------------------------------------------------------


def is_views(manifest: dict[str, Any]) -> bool:
    return manifest.get("layout", "copies") == "views"


def shard_paths(manifest: dict[str, Any]) -> list[str]:
    """Transitions shards (relative to OUT) of a views build; empty for copies."""
    return list(manifest.get("transitions", {}).get("shards", [])) if is_views(manifest) else []


def policy_facts(manifest: dict[str, Any] | Manifest, policy: str) -> PolicyFacts:
    """A built policy's facts, as its build recorded them."""
    if isinstance(manifest, Manifest):
        return manifest.policies[policy].facts
    return PolicyFacts.model_validate(manifest["policies"][policy]["facts"])


def sharing_params(manifest: dict[str, Any] | Manifest, policy: str) -> PolicyModel | None:
    """The spec's parameters of sharing policy ``policy`` (its registry model), or None when the
    spec has no such entry."""
    if isinstance(manifest, Manifest):
        return next((p for p in manifest.spec.sharing if p.kind == policy), None)
    for entry in (manifest.get("spec") or {}).get("sharing") or []:
        if isinstance(entry, dict) and entry.get("kind") == policy:
            return policy_kind(policy).params.model_validate(entry)
    return None
