# `make demo`: the whole pipeline on a small built-in configuration, in minutes on a laptop.
# Every artefact is one rule, so a second run only redoes what changed (a rebuilt binary counts).
# Scale knobs (override on the command line, e.g. `make demo DEMO_PER_FAMILY=3`):
DEMO ?= out/demo
SEED ?= 0
DEMO_FAMILIES ?= cuboid,cylinder,ellipsoid,annulus,prism,cup
DEMO_PER_FAMILY ?= 2
DEMO_VERTICES ?= 400
DEMO_GRASPS ?= 12
DEMO_YOUNGS ?= 5e4,5e5
DEMO_SUBSTEPS ?= 50
DEMO_EPOCHS ?= 4
DEMO_MAX_SAMPLES ?= 1500
DEMO_REFINE_SELECT ?= low:3,high:3,random:3
DEMO_REFINE_STEPS ?= 6

.PHONY: demo demo-clean
demo: build $(DEMO)/REPORT.md
	@echo "demo: report at $(DEMO)/REPORT.md"

demo-clean:
	rm -rf $(DEMO)

$(DEMO):
	mkdir -p $@

$(DEMO)/objects.parquet: $(BIN)/meshgen | $(DEMO)
	$(BIN)/meshgen family --families $(DEMO_FAMILIES) --per-family $(DEMO_PER_FAMILY) --seed $(SEED) \
	  --target-vertices $(DEMO_VERTICES) -o $@

$(DEMO)/grasps.parquet: $(DEMO)/objects.parquet $(BIN)/antipodal
	$(BIN)/antipodal -i $< --count $(DEMO_GRASPS) --seed $(SEED) -o $@

$(DEMO)/sims.parquet: $(DEMO)/objects.parquet $(DEMO)/grasps.parquet $(BIN)/femsim
	$(BIN)/femsim --objects $(DEMO)/objects.parquet --grasps $(DEMO)/grasps.parquet \
	  --youngs $(DEMO_YOUNGS) --substeps $(DEMO_SUBSTEPS) -o $@

$(DEMO)/graphs.parquet: $(DEMO)/objects.parquet $(DEMO)/grasps.parquet $(DEMO)/sims.parquet $(BIN)/graphify
	$(BIN)/graphify --objects $(DEMO)/objects.parquet --grasps $(DEMO)/grasps.parquet \
	  --sims $(DEMO)/sims.parquet --seed $(SEED) -o $@

$(DEMO)/model/config.json: $(DEMO)/graphs.parquet $(BIN)/train
	rm -rf $(DEMO)/model
	$(BIN)/train -i $< --model-dir $(DEMO)/model --split-column split_grasp --preset small \
	  --epochs $(DEMO_EPOCHS) --max-samples $(DEMO_MAX_SAMPLES) --lr-start 1e-3 --lr-end 1e-4 --seed $(SEED)

$(DEMO)/preds.parquet: $(DEMO)/model/config.json $(DEMO)/graphs.parquet $(BIN)/predict
	$(BIN)/predict --model-dir $(DEMO)/model -i $(DEMO)/graphs.parquet \
	  --split-column split_grasp --split test -o $@

$(DEMO)/metrics.parquet: $(DEMO)/preds.parquet $(DEMO)/sims.parquet $(DEMO)/objects.parquet $(BIN)/evaluate
	$(BIN)/evaluate --preds $(DEMO)/preds.parquet --truth $(DEMO)/sims.parquet \
	  --objects $(DEMO)/objects.parquet -o $@ --markdown $(DEMO)/tables.md --plots $(DEMO)/plots

$(DEMO)/fields/.done: $(DEMO)/preds.parquet $(DEMO)/sims.parquet $(DEMO)/objects.parquet $(BIN)/render
	$(BIN)/render --objects $(DEMO)/objects.parquet --truth $(DEMO)/sims.parquet \
	  --preds $(DEMO)/preds.parquet --out-dir $(DEMO)/fields
	touch $@

$(DEMO)/REPORT.md: $(DEMO)/metrics.parquet $(DEMO)/fields/.done pipelines/report.sh
	bash pipelines/report.sh $(DEMO) > $@.tmp && mv $@.tmp $@
