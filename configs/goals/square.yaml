# Five goals in the fleet frame (ENU metres from the fleet origin), 5 m above the ground.
goals:
  - {id: north, x: 0, y: 12, z: 5}
  - {id: east, x: 12, y: 0, z: 5}
  - {id: south, x: 0, y: -12, z: 5}
  - {id: west, x: -12, y: 0, z: 5}
  - {id: centre, pos: [0, 0, 5]}
