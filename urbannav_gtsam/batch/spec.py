"""The sweep spec of ``urbannav batch SPEC.yaml``: which datasets, seeds and configs to run.

::

    datasets:
      - path: ../shared/data/urbannav_hk_tst_20190428   # anything `urbannav replay PATH` accepts
        truth: null                                     # optional truth file (as --truth)
      - simulate: {city: procedural, seeds: [0, 1, 2], duration_s: 120, lidar: false}
    configs: [gnss_fgo, full]                           # presets or YAML files

Relative paths (datasets, truth, city and path files, nav files, config files) are relative to
the spec file. A simulated entry takes the options of ``urbannav simulate`` (``city``, ``path``,
``nav``, ``duration_s``, ``systems``, ``ground_height_m``, ``lidar``) plus ``seeds`` and ``sim``:
any further :class:`~urbannav_gtsam.sim.SimConfig` settings (``sim: {gnss: {pr_sigma_45_m: 0.5}}``).
Errors name the spec file and the line of the offending entry (:class:`SpecError`). Whether a
recorded dataset exists is not checked here: a missing one is a failed job, not a bad spec.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from ..config import ConfigError, RunConfig, load_config


class SpecError(ValueError):
    """A spec that is missing, not YAML or invalid; ``problems`` are (line or None, message)."""

    def __init__(self, path: Path, problems: list[tuple[int | None, str]]) -> None:
        self.path, self.problems = Path(path), problems
        super().__init__(
            "\n".join(
                f"{path}:{line}: {msg}" if line else f"{path}: {msg}" for line, msg in problems
            )
        )


class SimulateEntry(BaseModel):
    """A simulated dataset, one per seed (the options of ``urbannav simulate``)."""

    model_config = ConfigDict(extra="forbid")
    city: str = Field(
        "procedural", description="'procedural' or a building file (KML/GeoJSON/GeoPackage)"
    )
    path: str | None = Field(
        None,
        description="flight path file (week,tow,lat,lon,h CSV or TUM); needed with a city file",
    )
    nav: list[str] | None = Field(
        None, description="RINEX navigation files (default: the built-in constellation)"
    )
    seeds: list[int] = Field(
        [0], min_length=1, description="one dataset (and one job per config) per seed"
    )
    duration_s: float | None = Field(
        None, gt=0, description="truncate the flight to this many seconds"
    )
    systems: list[str] | None = Field(None, description="GNSS systems, RINEX letters among G, C, E")
    ground_height_m: float | None = Field(
        None, description="ellipsoidal ground height at the origin [m]"
    )
    lidar: bool = Field(True, description="simulate the VLP-16 scans")
    sim: dict[str, Any] = Field(default_factory=dict, description="further SimConfig settings")

    @field_validator("seeds")
    @classmethod
    def _distinct(cls, seeds: list[int]) -> list[int]:
        if len(set(seeds)) != len(seeds):
            raise ValueError("seeds repeat")
        return seeds

    @model_validator(mode="after")
    def _sim_config_valid(self) -> SimulateEntry:
        bad = {"seed", "duration_s"} & set(self.sim)
        if bad:
            raise ValueError(
                f"sim: {', '.join(sorted(bad))} belong in the entry itself (seeds, duration_s)"
            )
        try:
            self.sim_config(self.seeds[0])
        except ValidationError as exc:
            raise ValueError(
                "; ".join(
                    f"sim.{'.'.join(str(x) for x in e['loc'])}: {e['msg']}" for e in exc.errors()
                )
            ) from None
        return self

    def sim_config(self, seed: int):
        """The :class:`~urbannav_gtsam.sim.SimConfig` of one seed."""
        from ..sim.scenario import (
            SimConfig,  # the simulator is a leaf: imported only for simulated entries
        )

        data: dict[str, Any] = {**self.sim, "seed": seed, "duration_s": self.duration_s}
        if self.ground_height_m is not None:
            data["ground_height_m"] = self.ground_height_m
        gnss = dict(data.get("gnss") or {})
        if self.systems is not None:
            gnss["systems"] = [s.upper() for s in self.systems]
        lidar = dict(data.get("lidar") or {})
        lidar["enabled"] = self.lidar and lidar.get("enabled", True)
        data["gnss"], data["lidar"] = gnss, lidar
        return SimConfig.model_validate(data)


class DatasetEntry(BaseModel):
    """Either ``path`` (a recorded or already simulated dataset) or ``simulate``."""

    model_config = ConfigDict(extra="forbid")
    path: str | None = None
    truth: str | None = Field(
        None, description="truth file for a path entry (as `urbannav replay --truth`)"
    )
    name: str | None = Field(
        None, description="the dataset's name in batch.csv (default: folder name / city)"
    )
    simulate: SimulateEntry | None = None

    @model_validator(mode="after")
    def _one_kind(self) -> DatasetEntry:
        if (self.path is None) == (self.simulate is None):
            raise ValueError("give exactly one of 'path' and 'simulate'")
        if self.simulate is not None and self.truth is not None:
            raise ValueError("'truth' is for a path entry (a simulated dataset brings its own)")
        return self


class BatchSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    datasets: list[DatasetEntry] = Field(min_length=1)
    configs: list[str] = Field(min_length=1, description="preset names or YAML files")


class LoadedSpec:
    """A validated spec with its file, its folder (for relative paths) and the loaded configs."""

    def __init__(self, path: Path, spec: BatchSpec, configs: dict[str, RunConfig]) -> None:
        self.path, self.spec, self.configs = Path(path), spec, configs
        self.base_dir = self.path.resolve().parent

    def resolve(self, p: str | None) -> Path | None:
        """A path of the spec, relative to the spec's folder."""
        if p is None:
            return None
        q = Path(p).expanduser()
        return q if q.is_absolute() else (self.base_dir / q)


def _line_of(root: yaml.Node | None, loc: tuple) -> int | None:
    """The 1-based line of the YAML node at pydantic error location ``loc`` (the deepest that exists)."""
    node, line = root, (root.start_mark.line + 1) if root is not None else None
    for part in loc:
        nxt = at = None
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                if isinstance(k, yaml.ScalarNode) and k.value == str(part):
                    nxt, at = v, k  # the key's line: a block mapping's value starts on the next one
                    break
        elif (
            isinstance(node, yaml.SequenceNode) and isinstance(part, int) and part < len(node.value)
        ):
            nxt = at = node.value[part]
        if nxt is None:
            break
        node, line = nxt, at.start_mark.line + 1
    return line


def _load_configs(path: Path, spec: BatchSpec, root: yaml.Node) -> dict[str, RunConfig]:
    base = Path(path).resolve().parent
    configs: dict[str, RunConfig] = {}
    problems = []
    for i, name in enumerate(spec.configs):
        if name in configs:
            problems.append(
                (_line_of(root, ("configs", i)), f"configs.{i}: {name!r} is listed twice")
            )
            continue
        local = base / name
        try:
            configs[name] = load_config(local if local.is_file() else name)
        except ConfigError as exc:
            problems.append((_line_of(root, ("configs", i)), f"configs.{i}: {exc}"))
    if problems:
        raise SpecError(path, problems)
    return configs


def load_spec(path: Path) -> LoadedSpec:
    """Read and validate ``path``; :class:`SpecError` names the file and the line of each problem."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise SpecError(path, [(None, "no such spec file")]) from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError(path, [(None, f"cannot be read: {exc}")]) from exc
    try:
        root = yaml.compose(text)
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise SpecError(
            path,
            [(mark.line + 1 if mark else None, f"not valid YAML: {getattr(exc, 'problem', exc)}")],
        ) from exc
    if not isinstance(data, dict):
        raise SpecError(path, [(1, "expected a mapping with 'datasets' and 'configs'")])
    try:
        spec = BatchSpec.model_validate(data)
    except ValidationError as exc:
        problems = []
        for e in exc.errors():
            loc = tuple(e["loc"])
            where = ".".join(str(x) for x in loc)
            msg = e["msg"].removeprefix("Value error, ")
            problems.append((_line_of(root, loc), f"{where}: {msg}" if where else msg))
        raise SpecError(path, problems) from exc
    seen: dict[str, int] = {}
    for i, entry in enumerate(spec.datasets):
        dump = entry.model_dump_json()
        if dump in seen:  # the same jobs twice would share one job folder
            raise SpecError(
                path,
                [
                    (
                        _line_of(root, ("datasets", i)),
                        f"datasets.{i}: the same entry as datasets.{seen[dump]}",
                    )
                ],
            )
        seen[dump] = i
    return LoadedSpec(path, spec, _load_configs(path, spec, root))
