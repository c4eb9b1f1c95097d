"""Procedural indoor scenes with exact ground truth, and writers of every raw dataset layout.

>>> seq = generate_sequence(SynthConfig(seed=0, num_frames=30))
>>> scan_path = write_layout(seq, "out", layout="scannet-sens")
"""

from cnmprep.synth.layouts import DEFAULT_SCAN_NAMES, LAYOUTS, scan_path, write_ground_truth, write_layout
from cnmprep.synth.scene import GTPlane, Room
from cnmprep.synth.sequence import SynthConfig, SynthFrame, SynthSequence, generate_sequence, look_at

__all__ = ["DEFAULT_SCAN_NAMES", "LAYOUTS", "GTPlane", "Room", "SynthConfig", "SynthFrame", "SynthSequence",
           "generate_sequence", "look_at", "scan_path", "write_ground_truth", "write_layout"]
