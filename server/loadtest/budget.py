"""The latency budget file (``deployments/latency_budget.yaml``) as typed pydantic models.

Loaded with ``yaml.safe_load`` and validated strictly (unknown keys are refused, so a typo such as
``p59_ms`` is an error, not a silently unchecked limit). Every failure to read or validate the file is a
:class:`BudgetError` with a one-line message naming the file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

#: The shipped budget, next to the package in a source checkout.
SHIPPED_BUDGET = Path(__file__).resolve().parents[2] / "deployments" / "latency_budget.yaml"

ENDPOINT_NAMES = ("route", "plan", "answer")


class BudgetError(ValueError):
    """The budget file cannot be read or does not describe a valid budget."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Limits(_Strict):
    """What a scenario must achieve; ``None`` means not checked."""

    p50_ms: float | None = Field(default=None, gt=0)
    p95_ms: float | None = Field(default=None, gt=0)
    min_throughput_rps: float | None = Field(default=None, gt=0)
    max_error_rate: float | None = Field(default=None, ge=0, le=1)


class Scenario(Limits):
    """A fixed client concurrency and the limits it must meet."""

    name: str = Field(min_length=1)
    concurrency: int = Field(ge=1)


class Defaults(_Strict):
    base_url: str = "http://127.0.0.1:8000"
    method: Literal["GET", "POST"] = "POST"
    warmup_requests: int = Field(default=5, ge=0)
    measured_requests: int = Field(default=200, ge=1)
    request_timeout_s: float = Field(default=30.0, gt=0)
    #: Applies to every scenario that does not set ``max_error_rate`` itself (an explicit null opts out).
    max_error_rate: float | None = Field(default=0.0, ge=0, le=1)


class EndpointBudget(_Strict):
    path: str
    method: Literal["GET", "POST"] | None = None
    body: dict[str, Any] = Field(default_factory=dict)
    warmup_requests: int | None = Field(default=None, ge=0)
    measured_requests: int | None = Field(default=None, ge=1)
    request_timeout_s: float | None = Field(default=None, gt=0)
    scenarios: list[Scenario] = Field(min_length=1)

    @field_validator("path")
    @classmethod
    def _absolute_path(cls, value: str) -> str:
        if not value.startswith("/") or value.startswith("//") or "://" in value:
            raise ValueError("must be a path on the server starting with one '/', e.g. /route")
        return value


class Budget(_Strict):
    version: Literal[1]
    target: dict[str, Any] = Field(default_factory=dict)
    defaults: Defaults = Field(default_factory=Defaults)
    endpoints: dict[str, EndpointBudget] = Field(min_length=1)

    def endpoint(self, name: str) -> EndpointBudget:
        try:
            return self.endpoints[name]
        except KeyError:
            raise BudgetError(f"the budget has no endpoint {name!r} (it has {', '.join(self.endpoints)})") from None

    def resolved(self, name: str) -> ResolvedEndpoint:
        """One endpoint with the defaults filled in."""
        ep = self.endpoint(name)
        d = self.defaults
        scenarios = []
        for sc in ep.scenarios:
            if "max_error_rate" not in sc.model_fields_set:  # absent: inherit; explicit null: not checked
                sc = sc.model_copy(update={"max_error_rate": d.max_error_rate})
            scenarios.append(sc)
        return ResolvedEndpoint(
            name=name, path=ep.path, method=ep.method or d.method, body=dict(ep.body),
            warmup_requests=d.warmup_requests if ep.warmup_requests is None else ep.warmup_requests,
            measured_requests=ep.measured_requests or d.measured_requests,
            request_timeout_s=ep.request_timeout_s or d.request_timeout_s,
            default_max_error_rate=d.max_error_rate, scenarios=scenarios)


class ResolvedEndpoint(BaseModel):
    name: str
    path: str
    method: Literal["GET", "POST"]
    body: dict[str, Any]
    warmup_requests: int
    measured_requests: int
    request_timeout_s: float
    default_max_error_rate: float | None
    scenarios: list[Scenario]

    def scenario_for(self, concurrency: int) -> Scenario:
        """The budget's scenario at this concurrency, or an ad-hoc one checking only the default error rate."""
        for sc in self.scenarios:
            if sc.concurrency == concurrency:
                return sc
        return Scenario(name=f"ad-hoc-c{concurrency}", concurrency=concurrency,
                        max_error_rate=self.default_max_error_rate)


def _where(loc: tuple[Any, ...]) -> str:
    return ".".join(str(p) for p in loc) or "(top level)"


def parse_budget(data: Any, source: str = "budget") -> Budget:
    """Validate already-parsed YAML/JSON data."""
    if not isinstance(data, dict):
        raise BudgetError(f"{source}: expected a mapping at the top level, got {type(data).__name__}")
    try:
        return Budget.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors()
        parts = [f"{_where(e['loc'])}: {e['msg']}" for e in errors[:3]]
        more = f" (and {len(errors) - 3} more)" if len(errors) > 3 else ""
        raise BudgetError(f"{source}: invalid budget: {'; '.join(parts)}{more}") from None


def load_budget(path: Path | str | None = None) -> Budget:
    """Read and validate a budget file (default: the shipped ``deployments/latency_budget.yaml``)."""
    import yaml

    path = Path(path) if path is not None else default_budget_path()
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise BudgetError(f"cannot read budget {path}: {reason}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise BudgetError(f"{path}: not valid YAML{at}: {problem}") from None
    return parse_budget(data, str(path))


def default_budget_path() -> Path:
    """The shipped budget beside the package, else ``deployments/latency_budget.yaml`` under the cwd."""
    if SHIPPED_BUDGET.is_file():
        return SHIPPED_BUDGET
    return Path.cwd() / "deployments" / "latency_budget.yaml"
