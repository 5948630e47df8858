"""The command layer: one library function per job of the two front ends.

``diffffd mesh``, ``show``, ``render``, ``animate``, ``fit`` and ``demo`` (the CLI) and the
editor's export and fit run the same functions, so they agree on every policy (colour/grey
pairs, alpha, backgrounds, playback). A front end only translates its arguments (argv, a
WebSocket message) into a call here and reports the result; the jobs read and write files
through :mod:`diffffd._io` and compute through the library below.

=====================  ==============================================  ======================
job                    function                                        front ends
=====================  ==============================================  ======================
mesh from an image     :func:`~diffffd._commands.mesh.write_mesh_from_image`  ``diffffd mesh``
draw a mesh / pose     :func:`~diffffd._commands.show.write_overlay`   ``diffffd show``
render a scene's pose  :func:`~diffffd._commands.render.write_scene_render`  ``diffffd render``
a scene's film         :func:`~diffffd._commands.film.write_scene_animation`  ``animate``, editor
fit a scene            :func:`~diffffd._commands.fit.fit_scene`,
                       :func:`~diffffd._commands.fit.write_fit`        ``diffffd fit``, editor
track a film           :func:`~diffffd._commands.track.write_track`,
                       :func:`~diffffd._commands.track.track`          ``diffffd track``
the demo               :func:`diffffd._demo.write_demo`                ``diffffd demo``
=====================  ==============================================  ======================
"""
