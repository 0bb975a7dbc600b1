"""Recording: every teleoperation episode as an MCAP file, exported to LeRobot v3, replayed.

Heavy parts (the exporter's rendering and video encoding, replay's twin) are imported only
by the modules that need them.
"""

from server.recording.reader import ArmTrack, Episode, load_episode, read_mcap, recover
from server.recording.service import Recording, RecordingService, Status, cell_to_dict
from server.recording.source import LoopSource, StateSource
from server.recording.writer import EpisodeWriter, WriterStats

__all__ = [
    "ArmTrack",
    "Episode",
    "EpisodeWriter",
    "LoopSource",
    "Recording",
    "RecordingService",
    "StateSource",
    "Status",
    "WriterStats",
    "cell_to_dict",
    "load_episode",
    "read_mcap",
    "recover",
]
