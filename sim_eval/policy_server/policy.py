"""The policies a server serves: :class:`CoralPolicy` (base + ``ExpertManager``, routing on the
instruction) and :class:`LocalLibraryResolver` (a folder of expert files, routed like the registry).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from manager.errors import ConfigError, PolicyServerError
from manager.text import normalize_instruction
from manager.types import Resolution
from sim_eval.policy_server.codec import PROTOCOL
from sim_eval.policy_server.observations import check_observation


class ServedPolicy(Protocol):
    """What the server serves: ``infer(observation) -> {"actions": array, ...}``."""

    metadata: dict[str, Any]

    def infer(self, observation: dict[str, Any]) -> dict[str, Any]: ...


class LocalLibraryResolver:
    """A :class:`manager.types.Resolver` over a folder of expert files, routed as the registry path routes.

    For a robot (or a LIBERO node) without a registry: the instruction in each file's
    header names its task, and a request's instruction goes through the same
    :class:`manager.router.InstructionRouter` a :class:`manager.resolver.RegistryResolver`
    builds over its catalog (exact after normalization, then embedding with the
    word-level check). When the router abstains, the base model runs, with the
    router's reason, as on the registry path.
    """

    def __init__(
        self, folder: str | Path, *, backbone_hash: str | None = None, router_options: Mapping[str, Any] | None = None
    ) -> None:
        import hashlib

        from manager.format import inspect_expert, parse_header
        from manager.router import InstructionRouter, RouteResult

        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise ConfigError(f"{self.folder} is not a folder of expert files", field="experts_dir")
        self.index: dict[str, tuple[Path, str]] = {}
        spelled: list[str] = []
        for path in sorted(self.folder.glob("*.safetensors")):
            meta = inspect_expert(parse_header(path)).metadata
            if backbone_hash and meta.backbone_hash and meta.backbone_hash != backbone_hash:
                continue
            key = normalize_instruction(meta.task_instruction or "")
            if not key:
                continue  # no instruction: nothing could route to it
            if key in self.index:
                raise ConfigError(
                    f"{path.name} and {self.index[key][0].name} both claim {meta.task_instruction!r}",
                    field="experts_dir",
                    fix="Keep one expert per instruction in the folder.",
                )
            self.index[key] = (path, hashlib.sha256(path.read_bytes()).hexdigest())
            spelled.append(str(meta.task_instruction))
        self.router = InstructionRouter.from_instructions(spelled, **dict(router_options or {}))
        self.last_route: RouteResult | None = None

    def resolve(self, instruction: str) -> Resolution:
        t0 = time.perf_counter()
        route = self.router.route(instruction.strip())
        self.last_route = route
        timings = {"route": time.perf_counter() - t0}
        if route.instruction is None:  # the registry path's abstention, word for word
            closest = (
                f" (closest: {route.candidate!r})" if route.candidate and route.candidate not in route.reason else ""
            )
            return Resolution(
                None,
                "none",
                None,
                route.score,
                route.runner_up,
                route.runner_up_score,
                reason=f"{route.reason}{closest}",
                timings=timings,
            )
        path, sha = self.index[normalize_instruction(route.instruction)]
        return Resolution(
            path,
            route.method,
            route.instruction,
            route.score,
            route.runner_up,
            route.runner_up_score,
            sha256=sha,
            reason=f"{route.reason}; {path.name} in {self.folder}",
            timings=timings,
        )


class CoralPolicy:
    """Base model + :class:`manager.merge.ExpertManager`, routing each request by its ``prompt``.

    The merge happens only when the prompt changes (an episode keeps its
    instruction), so steady-state requests cost one forward pass.
    """

    def __init__(self, model: Any, *, backbone_hash: str, resolver: Any = None, name: str = "coral") -> None:
        from sim_eval.compat import expert_manager

        self.model = model
        self.backbone = backbone_hash
        self.manager = expert_manager(model, backbone_hash, resolver)
        self._prompt: str | None = None
        self._route: dict[str, Any] = {"expert_id": None, "expert_sha256": None, "route_method": "none"}
        cfg = getattr(model, "cfg", None)
        self.state_dim: int | None = getattr(cfg, "state_dim", None)
        self.metadata = {
            "protocol": PROTOCOL,
            "policy": name,
            "backbone_hash": backbone_hash,
            "routing": resolver is not None,
            "action_dim": getattr(cfg, "action_dim", None),
            "action_horizon": getattr(cfg, "chunk", None),
            "state_dim": self.state_dim,
        }

    @classmethod
    def from_files(
        cls,
        base_model: str | Path,
        *,
        registry: str | None = None,
        token: str | None = None,
        experts_dir: str | Path | None = None,
        cache_dir: str | Path | None = None,
    ) -> CoralPolicy:
        """The base checkpoint with a registry resolver (``registry``) or a local library (``experts_dir``).

        Both route with :class:`manager.router.InstructionRouter`; ``cache_dir`` holds downloaded
        experts and the router's catalog embeddings.
        """
        from sim_eval.compat import backbone_hash
        from sim_eval.policy import load_policy

        model = load_policy(base_model)
        h = backbone_hash(model)
        resolver: Any = None
        if experts_dir is not None:
            # Catalog embeddings persist where the registry path keeps them (<cache>/embeddings),
            # so a restart embeds nothing.
            options = {"cache_dir": Path(cache_dir) / "embeddings"} if cache_dir else {}
            resolver = LocalLibraryResolver(experts_dir, backbone_hash=h, router_options=options)
        elif registry:
            from manager.cache import ExpertCache
            from manager.client import RegistryClient
            from manager.resolver import RegistryResolver

            resolver = RegistryResolver(
                RegistryClient(registry, token),
                ExpertCache(Path(cache_dir) if cache_dir else None),
                backbone_hash=h,
                progress=False,
                mark_active=False,
            )
        return cls(model, backbone_hash=h, resolver=resolver, name=Path(base_model).name)

    def _activate(self, prompt: str) -> None:
        if prompt == self._prompt:
            return
        if self.manager.resolver is None:
            self._prompt = prompt
            return
        report = self.manager.activate(prompt)  # route, fetch, verify, restore the previous expert, merge
        res = report.resolution
        sha = report.sha256 or (res.sha256 if res is not None else None)
        if sha is None and report.path is not None and Path(report.path).is_file():
            import hashlib  # the identity we report must be the bytes that were merged

            sha = hashlib.sha256(Path(report.path).read_bytes()).hexdigest()
        self._route = {
            "expert_id": res.expert_id if res is not None else None,
            "expert_sha256": sha,
            "expert_name": report.expert,
            "route_method": report.method,
            "route_score": report.score,
            "route_reason": report.reason[:300],
        }
        self._prompt = prompt

    def infer(self, observation: dict[str, Any]) -> dict[str, Any]:
        # The whole observation is checked before routing, so a refused request never switches the merged expert.
        prompt, state = check_observation(observation, self.state_dim)
        t0 = time.perf_counter()
        self._activate(prompt)
        t1 = time.perf_counter()
        batched = state.ndim == 2  # our extension: [B, D] states -> [B, H, A] actions for lockstep rollouts
        with self.manager.inference():
            actions = np.asarray(
                self.model.act([prompt] * (len(state) if batched else 1), state if batched else state[None])
            )
        t2 = time.perf_counter()
        if not np.isfinite(actions).all():  # a robot must never receive NaN or inf, whatever produced them
            raise PolicyServerError(
                "the policy produced non-finite actions for this observation; none were sent",
                field="actions",
                fix="The state is finite but far outside what the policy was trained on, or the checkpoint is broken: "
                "check the state's units and the model.",
            )
        return {
            "actions": (actions if batched else actions[0]).astype(np.float32),
            **self._route,
            "policy_timing": {"route_ms": (t1 - t0) * 1e3, "infer_ms": (t2 - t1) * 1e3},
        }
