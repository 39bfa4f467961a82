"""Names of the cell's locations, devices and objects as the robot gateway defines them
(docs/gateway.md); the workflows refer to these, never to raw strings."""

from __future__ import annotations

INCUBATOR = "incubator"
MICROSCOPE = "microscope"
DECAPPER = "decapper"
HEATER = "heater"
TRYPSIN_DISPENSER = "trypsin_dispenser"
BALANCE = "balance"  # under the flask holder

INCUBATOR_SLOTS = ("incubator_shelf_1", "incubator_shelf_2", "incubator_shelf_3")
STORAGE_SLOTS = tuple(f"storage_slot_{i}" for i in range(1, 6))
MICROSCOPE_STAGE = "microscope_stage"
FLASK_HOLDER = "flask_holder"
DECAPPER_SEAT = "decapper"
HEATER_PLATE = "heater"
WASH_STATION = "wash_bottle_station"
WASTE_LOCATION = "waste"

MEDIA_BOTTLE = "media_bottle"
WASH_BOTTLE = "wash_bottle"
WASTE = "waste"
TRYPSIN = "trypsin_dispenser"

# Roles a workflow refers to that always name the same object.
FIXED_ROLES = {"media": MEDIA_BOTTLE, "wash": WASH_BOTTLE, "waste": WASTE, "trypsin": TRYPSIN}
