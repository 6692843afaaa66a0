"""Small utilities shared by every part: SE(2) poses (:mod:`.poses`), 2-D geometry (:mod:`.geometry2d`),
atomic file writing (:mod:`.io`) and pictures of plans (:mod:`.visualisation`)."""
