"""The virtual light stage's builtin content: scenes, materials and the stage itself."""

#: Names of the builtin scenes (``srf.capture.scenes.builtin_scene``).
SCENES = ("doll", "materials", "bunny", "mug")
#: Builtin scenes only the Mitsuba backend captures (refraction: ``srf acquire --backend mitsuba``).
MITSUBA_SCENES = ("mug",)
