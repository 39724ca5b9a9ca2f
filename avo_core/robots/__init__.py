"""Robot models: the Allegro V4 right hand (``avo_core.robots.allegro``)."""
