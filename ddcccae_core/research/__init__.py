"""Research tooling, never imported inside Blender: the torch model and its training and export
(``model``, ``train``, ``export``), corpora (``dataset``), the paper's tables and the GENEA
measures (``analysis``, ``evaluate``, ``metrics``), the field's measures beside them (``fgd``,
``beats``, ``scoring``, with ``report`` for the evaluation page) and the analysis of study ratings
(``ratings``).
Only ``cli`` imports it; the extension zip leaves the folder out.
"""
