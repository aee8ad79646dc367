"""Benchmarks of poro-nerfacto: scripts, not tests. Run each from the repo root as a module, one at a time (two timing runs on two cores distort each other)::

    python -m benchmarks.scoreboard --quick

Study scripts (each writes its report, with the command that made it, under ``benchmarks/results``):

- ``scoreboard``: poro-nerfacto against stock nerfacto at equal wall-clock training time;
- ``ablation_mle``: poro-nerfacto's MSE loss against its MLE loss;
- ``variants``: poro-nerfacto with one setting changed at a time (``skipping``, ``warmup``, ``field``, ``widths``);
- ``activation_study`` (runs ``variants activation``, ``mesh_iou`` and ``activation_summary``): density against
  porosity over seeds;
- ``mesh_iou``: the level-set mesh's silhouette IoU beside the renderer's;
- ``bench_compositing``, ``bench_encoding``, ``bench_field``, ``bench_occupancy``, ``bench_host_memory``: the
  speed of one component against nerfstudio's (or nerfacc's) own; ``bench_render``: one viewer frame of a trained run;
- ``own_capture``: a user's own capture through ns-process-data; ``interrupted_resume``: Ctrl-C and resume;
- ``harness``: the harness alone (rows only).

Each script's docstring gives its command line. A path the command names outside the repo (a machine-local runs folder)
is written in the results as a placeholder (``--runs-dir RUNS``; ``provenance``).

What they share: ``provenance`` (commit, machine, load, software, date, command: every report's header), ``runs``
(RunSpec, one run, state.json resume), ``sweep`` (many runs, one CSV), ``methods`` (the TrainerConfigs, the LPIPS
stub), ``scenes`` (the protocol's views), ``evaluation``, ``reports`` and ``plots``, ``files`` (atomic writes,
the CSV), ``cli`` (the shared flags).

Importing the package imports nothing else.
"""
