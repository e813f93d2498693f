"""The add-on's user interface: scene and armature properties, preferences, operators and the
Gestures panels of the 3D View and the Video Sequencer. Thin: each operator gathers its
settings and calls a function of the add-on's work modules (``generate``, ``scene``, ``render``).
"""
