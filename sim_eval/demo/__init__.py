"""``coral demo``: the whole CORAL loop on this machine, end to end, in one command, on two task families.

1. start a registry on the embedded default (``coral serve``: SQLite + a local
   blob folder in the data dir) and make an admin token;
2. pre-train the base policy on oracle demonstrations of ``coral-tabletop``
   (its tokenizer knows the words of ``coral-doors`` too, but it never sees a
   door), register it as a backbone;
3. record fine-tuning demonstrations of both families (for the tabletop a fresh
   set, not the pre-training one, so its validation episodes are new to the base);
4. for each family and each of three training seeds, the paper's comparison
   (:mod:`sim_eval.comparison`): independent, joint and sequential full
   fine-tuning and one LoRA expert per task, all with the same training
   episodes, gradient steps per task and best-by-validation checkpoints, in
   worker processes;
5. push the first seed's experts of both families to the registry and run the
   evaluation job on them (``coral-eval run``: route, merge, roll out, post);
   evaluate everything else locally on the same episode seeds per training seed;
6. print per family the success of every approach per task and on the mean with
   95% Wilson intervals, the per-seed means, the storage of each approach, and
   which of the paper's claims the numbers hold and which they do not
   (``--results FILE`` writes all of it as JSON).

Everything is seeded and runs one torch thread per process, so a rerun on the
same machine prints the same tables.

``--quick`` shrinks everything (two tasks per family, two seeds, a small model,
few steps and episodes) into a smoke run of a minute or two, used by the tests.

This package is imported by ``coral``'s plugin loader on every ``coral``
command, so it imports nothing heavy at module level.
"""

from __future__ import annotations

from sim_eval.demo.command import cmd_demo as cmd_demo
from sim_eval.demo.command import demo_command as demo_command
from sim_eval.demo.command import main as main
from sim_eval.demo.config import FAMILIES as FAMILIES
from sim_eval.demo.config import DemoConfig as DemoConfig
from sim_eval.demo.config import Family as Family
from sim_eval.demo.local_registry import LocalRegistry as LocalRegistry
from sim_eval.demo.local_registry import free_port as free_port
from sim_eval.demo.local_registry import stop_server as stop_server
from sim_eval.demo.local_registry import wait_until_healthy as wait_until_healthy
from sim_eval.demo.run import run_demo as run_demo
from sim_eval.demo.training import pretrain_base as pretrain_base
