//! Training labels rendered from a scene: BEV semantic map, agent boxes, expert trajectory.
