name: x
dimension: 2
  workspace: 3
