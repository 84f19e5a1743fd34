# expect-message: not valid YAML
schema: 1
name: [unclosed, list
vehicle: {}  #<-- ERROR (the parser notices the unclosed list here)
