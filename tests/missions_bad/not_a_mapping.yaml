# expect-message: expected a mission mapping
- just  #<-- ERROR
- a list
