"""A learning agent: the Flax actor-critics (:mod:`.networks`), the algorithm (:mod:`.actor_critic`, PureJaxRL-style
``make_train``), its checkpoints (:mod:`.checkpoints`) and a trained agent as a policy (:mod:`.agent`)."""
