"""Dataset making: behaviour-policy rollouts from cards, replay datasets from online runs, suites.

This floor stands above the trainer (a replay dataset is read from an ``offshift online``
run, a suite from its checkpoints) and writes through the data layer below it
(:mod:`offshift.data`: formats and cards only, which imports nothing from here).

* :mod:`offshift.collect.generate` -- ``generate(card)`` / ``build(card)``: make a card's data,
  check its checksum, write it into the local Minari root (``offshift datasets build``).
* :mod:`offshift.collect.rollout` -- behaviour-policy rollouts, deterministic per card seed.
* :mod:`offshift.collect.replay` -- the replay buffer of an online run as a dataset.
* :mod:`offshift.collect.suite` -- a D4RL-style suite of cards from one TD3 run
  (``offshift datasets suite``).
* :mod:`offshift.collect.common` -- what the makers share: seeded streams, episode lists, the
  metadata every made dataset carries.
"""
