# SPDX-License-Identifier: GPL-3.0-or-later
"""The batch command line without a user interface (``addon/batch.py`` runs :func:`main.run`).

    options       the parser and every check of an option or path, before any work
    process       the life of a run: temporary files, console and log, progress, signals, outputs
    import_check  rig and .blend files read first in a bounded child process (check-import)
    generate      generate: speech -> keys on a rig -> .blend (+ MP4, BVH)
    scene         scene: several characters, each with its own voice
    stimuli       stimuli: the renderer scheduler, SLURM arrays, --status, render-job
    main          commands() and main(): one ``error:`` line and the exit status

Nothing here imports bpy at import time: a refused command line is answered before Blender
starts (``process.import_bpy`` imports it when the work begins).
"""
