"""The D-DCCCAE model at inference time: ``runtime`` reads ``model.json`` + ``weights.npz`` and
runs speech features ``(T, Dx)`` to positions ``(T, 45, 3)`` at 20 fps in numpy (inside
Blender). Training lives in ``research``.
"""
