"""``ChannelClient``: the registry's channel routes, the long poll a watching robot holds, signed moves."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

import httpx

from manager.client import Conditional, RegistryClient
from manager.errors import CoralError
from manager.signing import Signature, SigningKey, approval_payload


class ChannelClient(RegistryClient):
    """:class:`RegistryClient` plus the channel routes (``ChannelClient(url, token)``, same options)."""

    @classmethod
    def alongside(cls, client: RegistryClient) -> ChannelClient:
        """A channel client for the same registry, token and limits as ``client`` (its own connections)."""
        if isinstance(client, ChannelClient):
            return client
        return cls(
            client.url,
            client.token,
            timeout=client.timeout,
            retries=client.retries,
            backoff=client.backoff,
            max_backoff=client.max_backoff,
        )

    # ------------------------------------------------------------------ reads
    def channel_state(
        self, backbone_hash: str, channel: str, *, etag: str | None = None, wait: float = 0
    ) -> Conditional:
        """One channel's state over all tasks; with ``etag`` and ``wait`` > 0, a long poll (304: unchanged)."""
        path = f"/backbones/{backbone_hash}/channels/{channel}"
        headers = {"If-None-Match": etag} if etag else None
        if wait <= 0 or not etag:
            resp = self._request("GET", path, headers=headers)
        else:
            # One attempt, with a read timeout longer than the wait: the caller's loop retries, so a watch
            # never stacks the client's retries on top of a minute-long poll.
            try:
                self.requests_sent += 1
                resp = self._http.get(
                    path,
                    params={"wait": f"{wait:g}"},
                    headers=headers,
                    timeout=httpx.Timeout(self.timeout + wait, connect=min(self.timeout, 10.0)),
                )
            except httpx.TransportError as exc:
                raise self._unavailable("GET", path, exc, 1) from None
            if resp.status_code not in (200, 304):
                raise self._error("GET", path, resp)
        if resp.status_code == 304:
            return Conditional(True, None, resp.headers.get("etag") or etag)
        return Conditional(False, dict(self._json(resp)), resp.headers.get("etag"))

    def list_channels(
        self, backbone_hash: str, *, channel: str | None = None, task: str | None = None
    ) -> list[dict[str, Any]]:
        params = {k: v for k, v in {"channel": channel, "task": task}.items() if v is not None}
        return list(self._json(self._request("GET", f"/backbones/{backbone_hash}/channels", params=params))["data"])

    def history(
        self, backbone_hash: str, *, channel: str | None = None, task: str | None = None
    ) -> Iterator[dict[str, Any]]:
        return self._paginate(f"/backbones/{backbone_hash}/channel-history", {"channel": channel, "task": task})

    def get_gate(self, backbone_hash: str, channel: str) -> dict[str, Any] | None:
        try:
            return dict(self._json(self._request("GET", f"/backbones/{backbone_hash}/channels/{channel}/gate")))
        except CoralError as exc:
            if getattr(exc, "status_code", None) == 404:
                return None
            raise

    def set_gate(self, backbone_hash: str, channel: str, policy: Mapping[str, Any]) -> dict[str, Any]:
        return dict(
            self._json(
                self._request("PUT", f"/backbones/{backbone_hash}/channels/{channel}/gate", json_body=dict(policy))
            )
        )

    def check_gate(self, expert_id: int, channel: str) -> dict[str, Any]:
        return dict(self._json(self._request("GET", f"/experts/{int(expert_id)}/gate", params={"channel": channel})))

    def expert_signatures(self, expert_id: int) -> list[dict[str, Any]]:
        return list(self._json(self._request("GET", f"/experts/{int(expert_id)}/signatures"))["data"])

    # ------------------------------------------------------------------ moves (admin)
    def _move(self, action: str, body: dict[str, Any]) -> dict[str, Any]:
        # One attempt, never retried: after a lost answer a retried rollback would roll back a second time.
        path = f"/channels/{action}"
        try:
            self.requests_sent += 1
            resp = self._http.post(path, json=body)
        except httpx.TransportError as exc:
            raise self._unavailable("POST", path, exc, 1) from None
        if resp.status_code not in (200, 201):
            raise self._error("POST", path, resp)
        return dict(self._json(resp))

    def promote(
        self,
        expert_id: int,
        channel: str,
        *,
        reason: str | None = None,
        key: SigningKey | None = None,
        check: bool = True,
    ) -> dict[str, Any]:
        """``promote`` (gate checked) or, with ``check=False``, ``set``; signed with ``key`` when given."""
        body: dict[str, Any] = {"expert_id": int(expert_id), "channel": channel}
        if reason:
            body["reason"] = reason
        if key is not None:
            body["signature"] = _signature_body(sign_expert(key, self.get_expert(expert_id), channel))
        return self._move("promote" if check else "set", body)

    def rollback(
        self, backbone_hash: str, task: str, channel: str, *, reason: str | None = None, key: SigningKey | None = None
    ) -> dict[str, Any]:
        body: dict[str, Any] = {"backbone_hash": backbone_hash, "task_instruction": task, "channel": channel}
        if reason:
            body["reason"] = reason
        if key is not None:
            # Sign the expert it goes back to: the one the history names (the server re-checks the match).
            target = self._rollback_target(backbone_hash, task, channel)
            body["signature"] = _signature_body(sign_expert(key, self.get_expert(target), channel))
        return self._move("rollback", body)

    def _rollback_target(self, backbone_hash: str, task: str, channel: str) -> int:
        stack: list[int | None] = []
        for ev in reversed(list(self.history(backbone_hash, channel=channel, task=task))):
            if ev["action"] == "rollback":
                if stack:
                    stack.pop()
            else:
                if not stack and ev.get("from_expert_id") is not None:
                    stack.append(ev["from_expert_id"])
                stack.append(ev["to_expert_id"])
        if len(stack) < 2 or stack[-2] is None:
            from manager.errors import ConflictError

            raise ConflictError(
                f"channel {channel!r} of {task!r} has no earlier expert to roll back to", field="channel"
            )
        return int(stack[-2])  # type: ignore[arg-type]


def _signature_body(sig: Signature) -> dict[str, str]:
    """A signature as the API's ``SignatureIn`` takes it (the key id is the registry's to compute)."""
    return {"public_key": sig.public_key, "payload": sig.payload, "signature": sig.signature}


def sign_expert(key: SigningKey, expert: Mapping[str, Any], channel: str) -> Signature:
    """The team key's approval of ``expert`` (an API record) for ``channel``, signed now."""
    payload = approval_payload(
        sha256=str(expert["sha256"]),
        backbone_hash=str(expert["backbone_hash"]),
        task=str(expert.get("normalized_instruction") or expert["task_instruction"]),
        channel=channel,
    )
    return key.sign(payload)


__all__ = ["ChannelClient", "sign_expert"]
