"""The secure hub's access control, generated from the graph: who may say what, and hear whom.

Input: the run name and each agent's in-neighbour list (plain lists; this module knows no model).
Output: a Zenoh 1.x `access_control` section (default deny) for the router hub of bus/session.py,
whose subjects are the certificate common names of `maic keys` (world, learner, supervisor,
observer, agent-<i>). Seen from the hub, a client's messages arrive on **ingress** and what the hub
forwards to it leaves on **egress**, so

  - saying something = `put` (or `liveliness_token`, `declare_queryable`, `reply`, `query`) ingress
    on the speaker's own keys only;
  - hearing something = `declare_subscriber` ingress (the wish) and `put` egress (the data) on the
    keys the listener may hear: a subscription wider than those (maic/<run>/**) is not declared
    onwards, and each sample is checked on its way out, so the session receives nothing else;
  - `declare_subscriber` / `declare_queryable` egress on maic/<run>/** lets a publisher or querier
    learn where its listeners are (without it a publisher that connected first reaches nobody);
    it carries key expressions, never data.

Agent i: puts on maic/<run>/agent/<i>/** (msg, consensus, result, trace) and its trajectory key;
hears the world, the learner's weights and status and the msg/consensus keys of its in-neighbours;
queries the weights. World: puts on world/**; hears every agent's result and the learner's status.
Learner: puts weights and status (also as replies to queries); hears world/** and the trajectories.
Observer: hears everything of the run, liveliness included, says nothing and holds no token.
Everyone but the observer holds its own liveliness token and watches everyone's.
"""
from __future__ import annotations

from typing import Sequence

from bus import keys

ALIVE_WATCH = ["declare_liveliness_subscriber", "liveliness_query"]


def _rule(rid: str, messages: list[str], flow: str, key_exprs: list[str]) -> dict:
    return {"id": rid, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": sorted(set(key_exprs))}


def _hear(rid: str, key_exprs: list[str]) -> list[dict]:
    return [_rule(f"{rid}-sub", ["declare_subscriber"], "ingress", key_exprs), _rule(f"{rid}-data", ["put"], "egress", key_exprs)]


def _say(rid: str, key_exprs: list[str]) -> list[dict]:
    return [_rule(f"{rid}-put", ["put"], "ingress", key_exprs)]


def _alive(run: str, rid: str, token: str | None) -> list[dict]:
    """Watch every liveliness token of the run; hold `token` (None: hold none)."""
    out = [_rule(f"{rid}-alive-watch", ALIVE_WATCH, "ingress", [keys.alive_all(run)]),
           _rule(f"{rid}-alive-see", ["liveliness_token", "reply"], "egress", [keys.alive_all(run)])]
    if token is not None:
        out.append(_rule(f"{rid}-alive-own", ["liveliness_token"], "ingress", [token]))
    return out


def _discover(run: str, rid: str) -> list[dict]:
    return [_rule(f"{rid}-discover", ["declare_subscriber", "declare_queryable"], "egress", [keys.run_all(run)])]


def _ask(rid: str, key_exprs: list[str]) -> list[dict]:
    """Query `key_exprs` (a queryable elsewhere) and get its replies."""
    return [_rule(f"{rid}-query", ["query"], "ingress", key_exprs), _rule(f"{rid}-reply", ["reply"], "egress", key_exprs)]


def _answer(rid: str, key_exprs: list[str]) -> list[dict]:
    """Serve queryables on `key_exprs`: declare them, receive the queries, reply."""
    return [_rule(f"{rid}-queryable", ["declare_queryable"], "ingress", key_exprs),
            _rule(f"{rid}-queries", ["query"], "egress", key_exprs), _rule(f"{rid}-answers", ["reply"], "ingress", key_exprs)]


def role_rules(run: str, ins: Sequence[Sequence[int]]) -> dict[str, list[dict]]:
    """identity -> its allow rules, for a run whose agent i has in-neighbours ins[i]; every key from bus/keys.py."""
    weights, status = keys.weights(run), keys.status(run)
    out = {
        "world": _say("world", [keys.world_all(run)]) + _hear("world", [keys.agent_results(run), status])
                 + _ask("world", [status]) + _alive(run, "world", keys.alive(run, "world")) + _discover(run, "world"),
        "learner": _say("learner", [weights, status]) + _answer("learner", [weights, status])
                   + _hear("learner", [keys.world_all(run), keys.trajectories(run)])
                   + _alive(run, "learner", keys.alive(run, "learner")) + _discover(run, "learner"),
        "supervisor": _alive(run, "supervisor", keys.alive(run, "supervisor")),
        "observer": _hear("observer", [keys.run_all(run)]) + _ask("observer", [status]) + _alive(run, "observer", None),
    }
    for i, srcs in enumerate(ins):
        rid = f"agent-{i}"
        heard = [keys.world_all(run), weights, status]
        heard += [key(run, j) for j in srcs for key in (keys.agent_msg, keys.agent_consensus)]
        out[rid] = (_say(rid, [keys.agent_own(run, i), keys.trajectory(run, i)]) + _hear(rid, heard)
                    + _ask(rid, [weights, status]) + _alive(run, rid, keys.alive(run, "agent", i)) + _discover(run, rid))
    return out


def access_control(run: str, ins: Sequence[Sequence[int]]) -> dict:
    """The hub's `access_control` config (default deny): one subject and one policy per identity."""
    rules, subjects, policies = [], [], []
    for name, own in role_rules(run, ins).items():
        rules += own
        subjects.append({"id": f"{name}-cert", "cert_common_names": [name]})
        policies.append({"id": f"{name}-policy", "rules": [r["id"] for r in own], "subjects": [f"{name}-cert"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}
