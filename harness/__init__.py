"""What ``cli.py``'s commands run, a module per concern (README: 'Layout'). Each module imports
only those above it in this list, never ``cli``:

- ``errors``: the one-line usage error;
- ``machine``: versions, the CPU and its kernels, the portable kernels;
- ``environments``: the envs by name, their options, defaults and extras;
- ``settings``: every ``man.Config`` field as an option of ``man train``, resolved to a run's settings;
- ``runfolder``: a run folder's files, checkpoints, weights and ``load``;
- ``display``: the console, the live display, the CSV and TensorBoard logs, the summary tables;
- ``figures``: ``curve.png`` and the comparison's figures and tables (``man plot``);
- ``train``: one run of ``man train``, from its plan to its results;
- ``report``: Table I (``man report``);
- ``jobs``: the runs of ``man compare`` and their local scheduler;
- ``cluster``: the same runs as Ray tasks (``man compare --ray``).
"""
