"""RegistryResolver against the shared live registry: route, pick the best expert, fetch, verify, offline."""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any

import httpx
import pytest

from manager.cache import ExpertCache
from manager.client import RegistryClient
from manager.errors import BackboneMismatchError, OfflineError
from manager.resolver import RegistryResolver
from manager.types import Resolution, Resolver
from tests.support.factories import fake_backbone_hash, make_expert_file
from tests.support.server import LiveRegistry, free_port

TASKS = [
    "put the cream cheese in the bowl",
    "put the wine bottle on top of the cabinet",
    "put the wine bottle on the rack",
]


@pytest.fixture(scope="module")
def catalog(
    live_registry: LiveRegistry,
    admin_headers: dict[str, str],
    write_token: str,
    admin_token: str,
    tmp_path_factory: pytest.TempPathFactory,
) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("resolver")
    bb = fake_backbone_hash(f"resolver-{uuid.uuid4().hex}")
    r = httpx.post(
        f"{live_registry.api}/backbones", json={"hash": bb, "name": "resolver"}, headers=admin_headers, timeout=30
    )
    assert r.status_code == 201, r.text
    out: dict[str, Any] = {"backbone": bb, "experts": {}}
    with RegistryClient(live_registry.url, write_token) as c:
        for i, task in enumerate(TASKS):
            out["experts"][task] = [
                c.push_expert(
                    make_expert_file(tmp / f"{i}-{v}.safetensors", instruction=task, backbone_hash=bb, seed=10 * i + v),
                    task_instruction=task,
                    backbone_hash=bb,
                    alpha=8.0,
                )
                for v in range(3)
            ]
        v1, v2, _v3 = out["experts"][TASKS[0]]
        # v1 is the best evaluated, v2 worse, v3 (newest) never evaluated: v1 wins
        c.post_evaluation(v1["id"], {"suite": "libero_goal", "task": TASKS[0], "episodes": 10, "successes": 9})
        c.post_evaluation(v2["id"], {"suite": "libero_goal", "task": TASKS[0], "episodes": 10, "successes": 4})
        # for the second task the best one is yanked: the next best is used
        w1, w2, _ = out["experts"][TASKS[1]]
        c.post_evaluation(w1["id"], {"suite": "libero_goal", "task": TASKS[1], "episodes": 10, "successes": 10})
        c.post_evaluation(w2["id"], {"suite": "libero_goal", "task": TASKS[1], "episodes": 10, "successes": 6})
    with RegistryClient(live_registry.url, admin_token) as admin:
        admin.yank_expert(w1["id"])
    return out


def test_resolves_a_paraphrase_to_the_best_expert(
    live_registry: LiveRegistry, catalog: dict[str, Any], tmp_path: Path
) -> None:
    import torch

    torch.set_num_threads(1)
    cache = ExpertCache(tmp_path / "cache")
    with RegistryClient(live_registry.url) as client:
        resolver: Resolver = RegistryResolver(client, cache, backbone_hash=catalog["backbone"])  # the protocol, typed
        assert isinstance(resolver, RegistryResolver)
        res = resolver.resolve("please place the cream cheese into the bowl")
        best = catalog["experts"][TASKS[0]][0]
        assert isinstance(res, Resolution)
        assert (res.method, res.instruction, res.expert_id, res.sha256) == (
            "embedding",
            TASKS[0],
            best["id"],
            best["sha256"],
        )
        assert res.path is not None and res.path.is_file() and res.score is not None and res.runner_up is not None
        assert {"catalog", "route", "fetch", "verify", "total"} <= set(res.timings)
        assert "success rate 0.90" in res.reason
        assert res.sha256 in {b.sha256 for b in cache.entries() if b.active}  # the merged expert is protected
        # the yanked best is skipped: w2 (0.6) beats the unevaluated w3
        res2 = resolver.resolve(TASKS[1])
        assert res2.method == "exact" and res2.expert_id == catalog["experts"][TASKS[1]][1]["id"]
        # only one active per process: switching releases the previous one
        assert {b.sha256 for b in cache.entries() if b.active} == {res2.sha256}
        # an out-of-catalog instruction: no path, a reason
        none = resolver.resolve("put the wine bottle in the basket")
        assert none.path is None and none.method == "none" and none.reason


def test_ids_and_sha256_resolve_directly(live_registry: LiveRegistry, catalog: dict[str, Any], tmp_path: Path) -> None:
    rec = catalog["experts"][TASKS[2]][0]
    cache = ExpertCache(tmp_path / "cache")
    with RegistryClient(live_registry.url) as client:
        resolver = RegistryResolver(client, cache, backbone_hash=catalog["backbone"])
        by_id = resolver.resolve(str(rec["id"]))
        assert by_id.method == "id" and by_id.sha256 == rec["sha256"] and by_id.instruction == TASKS[2]
        by_sha = resolver.resolve(rec["sha256"].upper())
        assert by_sha.method == "sha256" and by_sha.path == by_id.path
        other = RegistryResolver(client, cache, backbone_hash="0" * 64)
        with pytest.raises(BackboneMismatchError):
            other.resolve(str(rec["id"]))


def test_offline_uses_the_snapshot_and_the_cache(
    live_registry: LiveRegistry, catalog: dict[str, Any], tmp_path: Path
) -> None:
    cache = ExpertCache(tmp_path / "cache")
    with RegistryClient(live_registry.url) as client:
        online = RegistryResolver(client, cache, backbone_hash=catalog["backbone"]).resolve(TASKS[2])
    offline = RegistryResolver(None, cache, backbone_hash=catalog["backbone"])
    res = offline.resolve(TASKS[2].upper())
    assert res.path == online.path and "cached snapshot" in res.reason
    with pytest.raises(OfflineError, match="not in the cache"):
        offline.resolve(TASKS[1])  # routed fine, but its file was never fetched
    empty = RegistryResolver(None, ExpertCache(tmp_path / "empty"), backbone_hash=catalog["backbone"])
    with pytest.raises(OfflineError, match="no catalog snapshot"):
        empty.resolve(TASKS[2])


def test_unreachable_registry_falls_back_and_backs_off(
    catalog: dict[str, Any], live_registry: LiveRegistry, tmp_path: Path
) -> None:
    cache = ExpertCache(tmp_path / "cache")
    with RegistryClient(live_registry.url) as client:
        RegistryResolver(client, cache, backbone_hash=catalog["backbone"]).resolve(TASKS[2])
    with RegistryClient(f"http://127.0.0.1:{free_port()}", retries=0) as dead:
        resolver = RegistryResolver(dead, cache, backbone_hash=catalog["backbone"], catalog_ttl=0, retry_after=60)
        assert resolver.resolve(TASKS[2]).path is not None
        sent = dead.requests_sent
        assert resolver.resolve(TASKS[2]).path is not None
        assert dead.requests_sent == sent  # within retry_after the dead registry is not asked again


def test_expert_manager_activates_an_instruction_through_the_resolver(
    live_registry: LiveRegistry, catalog: dict[str, Any], tmp_path: Path
) -> None:
    """The paper's algorithm end to end: route, fetch if missing, verify, restore and merge."""
    torch = pytest.importorskip("torch")
    merge = pytest.importorskip("manager.merge")
    torch.manual_seed(0)
    attn = torch.nn.Module()
    attn.q_proj, attn.v_proj = torch.nn.Linear(32, 32), torch.nn.Linear(32, 32)
    layer = torch.nn.Module()
    layer.attn = attn
    model = torch.nn.Module()
    model.encoder = torch.nn.Module()
    model.encoder.layers = torch.nn.ModuleList([layer])  # paths match tests.support.factories' default targets
    w0 = attn.q_proj.weight.detach().clone()
    with RegistryClient(live_registry.url) as client:
        resolver = RegistryResolver(client, ExpertCache(tmp_path / "cache"), backbone_hash=catalog["backbone"])
        manager = merge.ExpertManager(model, catalog["backbone"], resolver=resolver)
        report = manager.activate("Put the cream cheese in the bowl!")
        assert report.method == "exact" and report.sha256 == catalog["experts"][TASKS[0]][0]["sha256"]
        assert any(k.startswith("resolve.") for k in report.timings) and "merge" in report.timings
        assert not torch.equal(attn.q_proj.weight, w0)
        off = manager.activate("put the wine bottle in the basket")  # not in the catalog: abstain, base model
        assert off.path is None and off.method == "none"
        assert torch.equal(attn.q_proj.weight, w0)
