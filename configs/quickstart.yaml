# Small scenes for the README quickstart: no distractors, so every instance of a frame is one of the
# six categories (its meta.txt lists the class of each instance id).
scene:
  num_objects: [1, 4]
  num_distractors: [0, 0]
