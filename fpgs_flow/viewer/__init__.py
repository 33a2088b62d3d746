"""``fpgs-flow view``: an interactive browser viewer of Gaussian scenes on
viser (nerfstudio's viewer library): the scene loading and its budget
(:mod:`.budget`), viser's splat arrays (:mod:`.splats`), camera
conversion (:mod:`.cameras`), what a pipeline shows (:mod:`.discover`)
and the server with its GUI (:mod:`.server`). viser is imported only when
a server starts."""
