"""GLC, the paper's video gaze network, as a gaze source: `--source glc --checkpoint PATH`.

Its parts are imported by module (`glc.model`, `glc.checkpoint`, ...), not re-exported here: a re-export
would make every part load the network and the checkpoint code first, through this package.
"""
