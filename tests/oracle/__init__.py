"""Independent oracles for hil's tests, written from docs/plant.md and the paper's facts
(/work/shared/reference/seed-facts.md), not from hil's code: nothing here imports hil's control,
plant, trajectory, node or sim modules."""
