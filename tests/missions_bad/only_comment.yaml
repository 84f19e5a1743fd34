# a mission file with nothing in it
