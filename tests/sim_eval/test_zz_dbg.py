from tests.sim_eval.test_policy_server import *  # noqa
def test_dbg(served, registry, trained):
    _, _, ids = registry
    state = _state(EVAL_SEED_BASE)
    with PolicyClient(served.url, timeout=60) as client:
        for t in [TASKS[1], TASKS[0], TASKS[1]]:
            r = client.infer({"prompt": trained.instructions[t], "state": np.stack([state, state])})
            print(t, {k: v for k, v in r.items() if k != "actions"})
