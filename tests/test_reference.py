"""The reference part of man.py stands alone: pasted into an empty file, it runs and its loop
learns; and the fast path (QNetworks, Agent) computes what it computes."""

import builtins
import json
import subprocess
import symtable
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

import man
from test_deep import reference_of, stacked_like  # tests/ is on the path

ROOT = Path(__file__).resolve().parent.parent
ALLOWED_IMPORTS = {"copy", "math", "collections", "numpy", "torch"}  # the block's own: the standard library, numpy, torch


def reference_block() -> str:
    """The lines of man.py strictly between the comment line with BEGIN REFERENCE and the one with END REFERENCE."""
    lines = (ROOT / "man.py").read_text().splitlines()
    begin = next(i for i, line in enumerate(lines) if line.startswith("#") and "BEGIN REFERENCE" in line)
    end = next(i for i, line in enumerate(lines) if line.startswith("#") and "END REFERENCE" in line)
    return "\n".join(lines[begin + 1:end]) + "\n"


def used_before_defined(source: str) -> list[str]:
    """The names that a top-level statement of ``source`` uses (in its own code or in the
    functions and classes it defines) before any earlier statement, or itself, defines them."""
    table = symtable.symtable(source, "reference", "exec")
    defined, missing = set(dir(builtins)), []

    def globals_of(t):
        names = set(t.get_globals()) if t.get_type() == "function" else set()
        names |= {s.get_name() for s in t.get_symbols() if s.is_global() or (t.get_type() == "module" and s.is_referenced())}
        for child in t.get_children():
            names |= globals_of(child)
        return names

    import ast

    tree = ast.parse(source)
    children = {child.get_name(): child for child in table.get_children()}
    for node in tree.body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            defined |= {(alias.asname or alias.name).split(".")[0] for alias in node.names}
            continue
        names = set()
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            names = globals_of(children[node.name]) - {node.name}
            for decorator in node.decorator_list:
                names |= {n.id for n in ast.walk(decorator) if isinstance(n, ast.Name)}
        else:
            names = {n.id for n in ast.walk(node) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Load)}
        missing += sorted(names - defined)
        defined |= {n.id for n in ast.walk(node) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store)}
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            defined.add(node.name)
    return missing


def test_the_block_uses_only_names_it_defined_above_and_imports_only_torch_numpy_and_the_standard_library():
    import ast

    block = reference_block()
    assert used_before_defined(block) == []
    imports = {alias.name.split(".")[0] for node in ast.walk(ast.parse(block)) if isinstance(node, ast.Import)
               for alias in node.names}
    imports |= {node.module.split(".")[0] for node in ast.walk(ast.parse(block)) if isinstance(node, ast.ImportFrom)}
    assert imports <= ALLOWED_IMPORTS, imports - ALLOWED_IMPORTS
    # the check itself can fail: a name from the engineering part, a name defined later
    assert used_before_defined(block + "\ndef f():\n    return masked(1, None)\n") == ["masked"]
    assert used_before_defined("def f():\n    return g()\n\ndef g():\n    return 1\n") == ["g"]


# What the fresh interpreter runs: the block, pasted into reference.py, imported with the
# project's modules out of reach; every part of it called once; then the loop on a small maze.
DRIVER = textwrap.dedent('''
    import json
    import os
    import sys

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # -I leaves the script's folder out

    class NotTheProject:  # the project's own modules cannot be imported: only the paste counts
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("man", "envs", "cli", "tabular", "_common"):
                raise ImportError(f"{name} is the project's, not the pasted block's")

    sys.meta_path.insert(0, NotTheProject())
    import numpy as np
    import torch

    # one thread, as in the tests' own process (conftest.py): on torch's default of one per core
    # this loop took 104 s where one thread took 17 s, beside two training runs on the 2 cores,
    # and ran past the 600 s timeout in the portable-kernel pass of .ci/run
    torch.set_num_threads(1)

    from goal_maze import GoalMaze, greedy_success  # tests/goal_maze.py: gymnasium and numpy only
    from reference import *  # the pasted block

    # every part once: both kinds of networks, every reading with and without masks, the loss, both updates
    torch.manual_seed(0)
    nvec, B = (3, 4, 2), 8
    s, s_next = torch.randn(B, 5), torch.randn(B, 5)
    a = torch.stack([torch.randint(K, (B,)) for K in nvec], dim=-1)
    r, d = torch.randn(B), (torch.rand(B) < 0.3).float()
    valid = [torch.rand(B, K) < 0.7 for K in nvec]
    for v in valid:
        v[:, 0] = True
    for shared in (False, True):
        q, q_target = (ReferenceQNetworks(5, nvec, (16, 8), shared_torso=shared) for _ in range(2))
        hard_update(q_target, q)
        for target in TARGETS:
            for masks in (None, valid):
                assert reference_targets(q, q_target, s, a, r, s_next, d, 0.9, target, masks, masks).shape == (B, 3)
            reference_loss(q, q_target, s, a, r, s_next, d, 0.9, target, "mse", valid, valid).backward()
        soft_update(q_target, q, 0.5)
        assert epsilon_greedy_chain(q, s[0], 0.5, np.random.default_rng(0)).shape == (3,)
    assert (split_index(flat_index(np.array([[2, 3, 1]]), nvec), nvec) == [[2, 3, 1]]).all()
    for tabular in (TabularMAQ((3, 3), target="chain"), TabularMAQ((3, 3), target="code"), TabularBranch((3, 3)),
                    TabularQ((3, 3))):
        tabular.update((0,), (1, 2), 1.0, (1,), False)
        tabular.act((0,))

    steps, seed = int(sys.argv[1]), int(sys.argv[2])
    greedy = lambda q: lambda s: greedy_chain(q, torch.as_tensor(s)[None])[0].numpy()  # noqa: E731
    untrained = reference_train(GoalMaze(), steps=0, seed=seed)
    learned = reference_train(GoalMaze(), steps=steps, eps_decay_steps=steps // 2, seed=seed)
    print(json.dumps({"learned": greedy_success(greedy(learned)), "untrained": greedy_success(greedy(untrained))}))
''')


def paste_and_run(folder: Path, steps: int, seed: int) -> dict:
    """The block as reference.py in ``folder``, beside corner_maze.py and the driver, run by a fresh
    interpreter in isolated mode (no PYTHONPATH, no user site); the driver's JSON result."""
    (folder / "reference.py").write_text(reference_block())
    (folder / "goal_maze.py").write_text((ROOT / "tests" / "goal_maze.py").read_text())
    (folder / "driver.py").write_text(DRIVER)
    done = subprocess.run([sys.executable, "-I", "driver.py", str(steps), str(seed)], cwd=folder,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.learning
def test_the_pasted_block_runs_alone_and_its_loop_learns_a_maze(tmp_path):
    """reference_train on goal_maze.GoalMaze (+1 at the target only), 4,000 steps: the greedy
    chain succeeds from the start cells; the same networks untrained (the control) do not.
    Measured over seeds 0–4 and four kernel paths (bench/learning_spread.py): 0.83 to 1.00
    learned, 0.00 to 0.08 untrained."""
    result = paste_and_run(tmp_path, 4_000, seed=0)
    assert result["learned"] >= 0.75, result
    assert result["untrained"] <= 0.3, result


# -- the fast path computes what the reference computes ------------------------------------


def masked_batch(nvec, batch_size=32, seed=0):
    """A batch of 5-dimensional observations with masks of s and s' (at least one valid action per level)."""
    rng = np.random.default_rng(seed)
    masks = []
    for _ in range(2):
        mask = rng.random((batch_size, sum(nvec))) < 0.6
        for offset in np.cumsum([0, *nvec[:-1]]):
            mask[:, offset] = True
        masks.append(mask)
    return man.Batch(rng.normal(size=(batch_size, 5)).astype(np.float32),
                     np.stack([rng.integers(K, size=batch_size) for K in nvec], axis=-1),
                     rng.normal(size=batch_size).astype(np.float32), rng.normal(size=(batch_size, 5)).astype(np.float32),
                     (rng.random(batch_size) < 0.2).astype(np.float32), *masks)


def per_level(mask, nvec):
    return None if mask is None else list(torch.split(torch.as_tensor(mask), nvec, dim=-1))


@pytest.mark.parametrize("shared", [False, True], ids=["own torsos", "shared torso"])
@pytest.mark.parametrize("masks", [False, True], ids=["no masks", "masks"])
@pytest.mark.parametrize("target", man.TARGETS)
def test_the_agent_computes_the_reference_outputs_targets_loss_gradient_and_update(target, masks, shared):
    nvec, gamma, tau, lr = (3, 4, 2), 0.9, 0.1, 1e-2
    agent = man.Agent(5, nvec, agent="man", target=target, hidden=(16, 8), lr=lr, gamma=gamma, tau=tau, seed=1,
                      shared_torso=shared, loss="huber")
    with torch.no_grad():  # a target net apart from the online one
        for p in agent.q_target.parameters():
            p.add_(0.1 * torch.randn_like(p))
    online, offline = man_reference(agent)
    batch = masked_batch(nvec)
    if not masks:
        batch = batch._replace(mask=None, mask_next=None)
    s, a, r, s_next, d = (torch.as_tensor(x) for x in batch[:5])
    mask, mask_next = (None if m is None else torch.as_tensor(m) for m in batch[5:])
    valid, valid_next = per_level(batch.mask, nvec), per_level(batch.mask_next, nvec)
    # outputs
    q = agent.q_online(agent.q_online.enrich(s, a))
    for k, K in enumerate(nvec):
        torch.testing.assert_close(q[k, :, :K], online(k, s, a))
    # targets
    y = man.reference_targets(online, offline, s, a, r, s_next, d, gamma, target, valid, valid_next)
    torch.testing.assert_close(agent.targets(s, a, r, s_next, d, mask, mask_next), y)
    # the loss and its gradient
    loss = agent.td_loss(s, a, r, s_next, d, mask, mask_next)
    reference_loss = man.reference_loss(online, offline, s, a, r, s_next, d, gamma, target, "huber", valid, valid_next)
    torch.testing.assert_close(loss, reference_loss)
    loss.backward()
    reference_loss.backward()
    for mine, theirs in zip(agent.q_online.parameters(), stacked_like(agent.q_online, online, grad=True)):
        torch.testing.assert_close(mine.grad, theirs)
    # one update: Adam on the loss, then the soft update of the target networks
    agent.optimizer.zero_grad()
    online.zero_grad()
    agent.update(batch)
    optimizer = torch.optim.Adam(online.parameters(), lr=lr)
    man.reference_loss(online, offline, s, a, r, s_next, d, gamma, target, "huber", valid, valid_next).backward()
    optimizer.step()
    man.soft_update(offline, online, tau)
    for mine, theirs in ((agent.q_online, online), (agent.q_target, offline)):  # the weights, padding left out
        for a_, b_ in zip(reference_of(mine).parameters(), theirs.parameters()):
            torch.testing.assert_close(a_.detach(), b_.detach(), atol=1e-6, rtol=1e-5)


def man_reference(agent):
    return reference_of(agent.q_online), reference_of(agent.q_target)


def test_the_hard_update_is_a_copy_of_the_online_networks():
    online, target = (man.ReferenceQNetworks(3, (2, 2), (4,)) for _ in range(2))
    man.hard_update(target, online)
    assert all(torch.equal(a, b) for a, b in zip(target.parameters(), online.parameters()))


class Draws:
    """An RNG whose random() gives the numbers asked for in turn, and whose integers() gives ``sub_action``."""

    def __init__(self, randoms, sub_action):
        self.randoms, self.sub_action = list(randoms), sub_action

    def random(self):
        return self.randoms.pop(0)

    def integers(self, high, *args, **kwargs):
        return self.sub_action


def test_a_random_sub_action_enters_the_enriched_state_of_the_later_greedy_ones():
    """a^1 drawn at random, a^2 greedy: a^2 = argmax Q^2(s, a^1), for a^1's own value, in the
    agent's acting (its ε draws forced), in its chain, and in the reference's ε-greedy chain."""
    agent = man.Agent(4, (3, 5), agent="man", hidden=(16,), seed=5)
    reference = reference_of(agent.q_online)
    s = torch.randn(1, 4, generator=torch.Generator().manual_seed(0))
    seconds = []
    for a1 in range(3):
        a2 = int(reference(1, s, torch.tensor([[a1, 0]])).argmax())  # Q^2 at u^2 = (s, a^1)
        seconds.append(a2)
        assert agent.chain(s, explored=lambda k: a1 if k == 0 else None).tolist() == [[a1, a2]]
        agent.rng, agent.epsilon = Draws([0.0, 0.99], a1), 0.5  # explore a^1 (0.0 < ε), not a^2
        assert agent.act(s[0].numpy()).tolist() == [a1, a2]
        assert man.epsilon_greedy_chain(reference, s[0], 0.5, Draws([0.0, 0.99], a1)).tolist() == [a1, a2]
    assert len(set(seconds)) > 1  # the test can fail: the greedy a^2 depends on a^1 here
