"""Things to test with, usable by downstream repos: the stand-in model, the synthetic sequence, the chunk simulator.

Nothing here is a real reconstructor: ``TinyReconstructor`` has random weights, and the chunk
simulator returns ground truth distorted the way feed-forward models distort it.
"""

from maskattn.testing.example_run import example_run
from maskattn.testing.simulate import SimulatedReconstructor, simulate_chunk_outputs
from maskattn.models.standin import StandinReconstructor, TinyAttention, TinyReconstructor
from maskattn.testing.synthetic import SyntheticSequence, synthetic_sequence

__all__ = ["example_run", "TinyReconstructor", "TinyAttention", "StandinReconstructor", "synthetic_sequence",
           "SyntheticSequence", "simulate_chunk_outputs", "SimulatedReconstructor"]
