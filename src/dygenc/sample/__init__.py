"""The embedded sample: a deterministic household world written in STAR's layout (:mod:`.star`) and
in AGQA 2.0's (:mod:`.agqa`)."""
