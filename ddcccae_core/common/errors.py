"""The one exception hierarchy of ddcccae_core.

Every error the core raises on bad input is a :class:`GestureError`; the add-on turns
them into ``self.report({'ERROR'}, str(err))`` and the command line into one line on
stderr and exit status 2. Messages name the offending file, joint or value.
"""


class GestureError(Exception):
    """Base class of every error the core raises on bad input or bad files."""


class AudioError(GestureError):
    """Audio that cannot be read or used: missing, empty, non-audio, NaN/Inf samples."""


class FeatureError(GestureError):
    """Features that cannot be computed or do not fit (wrong shape, too short, bad stats)."""


class BVHError(GestureError):
    """A BVH file that cannot be parsed, or whose motion does not match its hierarchy."""


class SkeletonError(GestureError):
    """A skeleton that lacks a joint the model needs, or an unknown joint name."""


class DatasetError(GestureError):
    """A corpus folder without usable speech/motion pairs."""


class ModelFileError(GestureError):
    """A model file (model.json / weights.npz / checkpoint) that is missing, corrupt or mismatched."""


class BoneMapError(GestureError):
    """A bone map that does not fit the armature it is applied to."""


class StudyError(GestureError):
    """A study plan, key or results file that cannot be used (names the file and the entry)."""


class OutputError(GestureError):
    """An output path that cannot be written: missing or unwritable folder, a folder given
    for a file, the same path as an input, a suffix the writer does not produce."""


class LibraryError(GestureError):
    """A motion library (``.npz`` + manifest) or a library source that cannot be used."""


class RangeError(GestureError):
    """A number outside its allowed range (:mod:`ddcccae_core.common.limits`); the message names the
    option or file field and the range."""
