"""offshift: what a reward shift r' = k*r + b does to value-based agents.

Data flows one way: source -> Transitions -> relabel -> Buffer -> algorithm.update
-> Trainer -> evaluate -> RunRecord -> leaderboard.
"""

__version__ = "0.1.0"
