"""Where the truck and its peers are: the pose and peer filters (filterpy) and map-matching onto the
site's cells."""
