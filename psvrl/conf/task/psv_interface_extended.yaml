# The PSV interface task on the extended plant (docs/psv_model.md, "The extended variant"):
# froth carryover through a thin froth and the stratified nozzle draw, psv_variant("extended").
# A test keeps these values equal to PSV_VARIANTS["extended"].
defaults:
  - psv_interface
  - _self_

plant:
  stratified_draw: true
  froth_carryover: 0.7
  carryover_length: 0.35
