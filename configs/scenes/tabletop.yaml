# A table with two boxes, a sphere and a cylinder in front of a wall. World frame: the camera's optical frame at the
# origin (x right, y down, z forward), so "up" is -y. Colours (material.color, RGB albedo) and the lighting are what the
# colour camera sees (docs/formats.md, "Colour"); the IR camera sees only the reflectance.
lighting: {ambient: 0.35, light_position_m: [0.6, -1.2, 0.2]}   # a lamp above, right of and behind the camera
objects:
  - name: wall
    primitive: plane
    size: [6.0, 5.0]
    pose: {translation: [0.0, 0.0, 2.2]}
    material: {reflectance: 0.8, color: [0.85, 0.82, 0.74]}
  - name: table
    primitive: box
    size: [1.4, 0.04, 0.8]
    pose: {translation: [0.0, 0.42, 1.5]}
    material: {reflectance: 0.6, color: [0.55, 0.36, 0.20]}
  - name: box_a
    primitive: box
    size: [0.2, 0.2, 0.2]
    pose: {translation: [-0.35, 0.30, 1.35], rotation_rpy_deg: [0.0, 25.0, 0.0]}
    material: {reflectance: 0.7, color: [0.80, 0.15, 0.12]}
  - name: box_b
    primitive: box
    size: [0.15, 0.35, 0.15]
    pose: {translation: [0.42, 0.225, 1.6]}
    material: {reflectance: 0.5, color: [0.15, 0.30, 0.75]}
  - name: ball
    primitive: sphere
    size: [0.11]
    pose: {translation: [0.0, 0.29, 1.25]}
    material: {reflectance: 0.9, color: [0.90, 0.75, 0.10]}
  - name: can
    primitive: cylinder
    size: [0.06, 0.24]
    pose: {translation: [0.18, 0.28, 1.15], rotation_rpy_deg: [90.0, 0.0, 0.0]}
    material: {reflectance: 0.8, color: [0.20, 0.60, 0.25]}
