"""Speech: audio reading and resampling (``audio``), the model's speech features at 20 fps
(``features``: openSMILE-exact MFCC12_E_D_A, raw waveform windows) and voice activity (``vad``).
numpy and the standard library (soundfile only for reading files outside Blender).
"""
