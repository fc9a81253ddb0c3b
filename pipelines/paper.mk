# pipelines/paper.mk: the paper's tables from raw data, at a chosen scale.
#
#   make paper-table1            Table I: four generalisation levels (grasp, modulus, object, real)
#   make paper-table2            Table II: unseen real objects per training group (groups by Chamfer distance)
#   make paper-table3            Table III: the ablations V1-V4 against the baseline
#   make paper-planning          grasp-planning box plots (sample-and-rank and refinement, femsim check)
#   make paper                   all four
#
# SCALE=laptop (default) runs in tens of minutes on 2 cores; SCALE=full is the paper's scale
# (60 primitives x 100 grasps, ten moduli, the paper preset for 25 epochs; use a GPU for training:
# PAPER_DEVICE=cuda). Every knob below can be overridden on the command line.
PAPER ?= out/paper
SCALE ?= laptop
ifeq ($(SCALE),study)
# `make study`: a mid-sized family on the CPU model, Table I and the planning check in under an
# hour on 2 cores (README: "A one-hour study on two cores")
PAPER_PER_FAMILY ?= 3
# 60 grasps per object with force ramps of 10 substeps (as the demo: more grasps buy more than
# finer ramps of the same grasps, and a ramp of 10 costs femsim less than half one of 50)
PAPER_GRASPS ?= 60
PAPER_FEMSIM_FLAGS ?= --substeps 10
PAPER_VERTICES ?= 300
PAPER_PRESET ?= cpu
# 6 epochs at the grasp, object and real levels; the modulus level's 12000-sample epochs (5
# moduli of every grasp) are larger, 3 of them keep the study within its hour
PAPER_EPOCHS ?= 6
PAPER_MODULUS_EPOCHS ?= 3
PAPER_TRAIN_FLAGS ?= --max-samples 12000 --max-val-samples 300 --substeps-per-graph 10 --batch-size 4 \
  --lr-start 2e-3 --lr-end 1e-4
PAPER_GRAPHIFY_FLAGS ?= --pad-spacing 0.005
PAPER_MODULI ?= 5e4,1.58e5,5e5,1.58e6,5e6
PAPER_SELECT ?= low:3,high:3,random:3
PAPER_STEPS ?= 6
PAPER_GROUPS ?= 3
PAPER_GROUP_SIZE ?= 4
else ifeq ($(SCALE),full)
PAPER_PER_FAMILY ?= 10
PAPER_GRASPS ?= 100
PAPER_VERTICES ?= 1000
PAPER_PRESET ?= paper
PAPER_EPOCHS ?= 25
PAPER_TRAIN_FLAGS ?=
PAPER_SELECT ?= low:10,high:10,random:10
PAPER_STEPS ?= 12
PAPER_GROUPS ?= 3
PAPER_GROUP_SIZE ?= 5
else
PAPER_PER_FAMILY ?= 2
PAPER_GRASPS ?= 8
PAPER_VERTICES ?= 300
PAPER_PRESET ?= small
PAPER_EPOCHS ?= 3
PAPER_TRAIN_FLAGS ?= --max-samples 2000 --lr-start 1e-3 --lr-end 1e-4
PAPER_SELECT ?= low:2,high:2,random:2
PAPER_STEPS ?= 6
PAPER_GROUPS ?= 3
PAPER_GROUP_SIZE ?= 4
endif
PAPER_DEVICE ?= auto
PAPER_MODULUS_EPOCHS ?= $(PAPER_EPOCHS)
PAPER_GRAPHIFY_FLAGS ?=
PAPER_FEMSIM_FLAGS ?=
# further refine flags of the planning check, e.g. --bf16 to rank the candidates in bfloat16
PAPER_REFINE_FLAGS ?=
# The default modulus of the reference simulator, and ten log-spaced moduli in 1e4..1e7 Pa.
PAPER_E0 ?= 5e5
PAPER_MODULI ?= 1e4,2.15e4,4.64e4,1e5,2.15e5,4.64e5,1e6,2.15e6,4.64e6,1e7
# Shapes outside the training categories for the unseen-real-object level (any OBJ/STL/PLY).
TEST_MESHES ?= datasets/shapes/lemon.obj datasets/shapes/strawberry.obj datasets/shapes/mustard.obj
REAL_IDS := $(basename $(notdir $(TEST_MESHES)))

P := $(PAPER)
TRAIN_ARGS = --preset $(PAPER_PRESET) --device $(PAPER_DEVICE) --seed $(SEED) $(PAPER_TRAIN_FLAGS)

.PHONY: paper paper-table1 paper-table2 paper-table3 paper-planning study
paper: paper-table1 paper-table2 paper-table3 paper-planning
# Table I at the grasp, modulus, object and real-object levels and the planning check on the held-out
# lemon, on the CPU model at a mid-sized scale (SCALE=study above), in out/study
study: build
	$(MAKE) paper-table1 paper-planning SCALE=study PAPER=out/study
	@echo "study: Table I at out/study/table1.md, planning at out/study/planning/table.md"
paper-table1: build $(P)/table1.md
	@echo "paper: Table I at $(P)/table1.md"
paper-table2: build $(P)/table2.md
	@echo "paper: Table II at $(P)/table2.md"
paper-table3: build $(P)/table3.md
	@echo "paper: Table III at $(P)/table3.md"
paper-planning: build $(P)/planning/table.md
	@echo "paper: planning box plots in $(P)/planning/"

# Objects: the primitive families, plus the test shapes, as one shard directory.
$(P)/objects/family.parquet: $(BIN)/meshgen
	mkdir -p $(@D)
	$(BIN)/meshgen family --per-family $(PAPER_PER_FAMILY) --seed $(SEED) --target-vertices $(PAPER_VERTICES) -o $@
$(P)/objects/real-%.parquet: $(BIN)/meshgen
	mkdir -p $(@D)
	$(BIN)/meshgen import $(filter %/$*.obj %/$*.stl %/$*.ply,$(TEST_MESHES)) --id $* --target-vertices $(PAPER_VERTICES) -o $@
OBJECTS := $(P)/objects/family.parquet $(foreach id,$(REAL_IDS),$(P)/objects/real-$(id).parquet)

# Grasps, one shard per objects file (the directory reads as one table).
$(P)/grasps/%.parquet: $(P)/objects/%.parquet $(BIN)/antipodal
	mkdir -p $(@D)
	$(BIN)/antipodal -i $< --count $(PAPER_GRASPS) --seed $(SEED) -o $@
GRASPS := $(patsubst $(P)/objects/%,$(P)/grasps/%,$(OBJECTS))
# kept after use (make would otherwise delete them as intermediates)
.SECONDARY: $(GRASPS)

# Simulations: E0 for the grasp/object/real levels, ten moduli for the modulus level. Each is a
# shard directory; $(P)/truth links every shard, the ground truth that evaluate reads.
$(P)/sims-e0/family.parquet: $(P)/grasps/family.parquet $(BIN)/femsim
	mkdir -p $(@D)
	$(BIN)/femsim --objects $(P)/objects/family.parquet --grasps $< --youngs $(PAPER_E0) $(PAPER_FEMSIM_FLAGS) --resume -o $@
$(P)/sims-e0/real-%.parquet: $(P)/grasps/real-%.parquet $(BIN)/femsim
	mkdir -p $(@D)
	$(BIN)/femsim --objects $(P)/objects/real-$*.parquet --grasps $< --youngs $(PAPER_E0) $(PAPER_FEMSIM_FLAGS) --resume -o $@
$(P)/sims-moduli/family.parquet: $(P)/grasps/family.parquet $(BIN)/femsim
	mkdir -p $(@D)
	$(BIN)/femsim --objects $(P)/objects/family.parquet --grasps $< --youngs $(PAPER_MODULI) $(PAPER_FEMSIM_FLAGS) --resume -o $@
SIMS_E0 := $(patsubst $(P)/grasps/%,$(P)/sims-e0/%,$(GRASPS))
# where E0 is one of the moduli, the family's E0 rows are in the moduli run too (the same
# simulations): the truth links them once
TRUTH_E0 = $(if $(filter $(PAPER_E0),$(subst $(comma),$(space),$(PAPER_MODULI))),$(filter-out %/family.parquet,$(SIMS_E0)),$(SIMS_E0))
$(P)/truth/.done: $(SIMS_E0) $(P)/sims-moduli/family.parquet
	mkdir -p $(@D)
	for f in $(TRUTH_E0); do ln -sfn ../sims-e0/$$(basename $$f) $(@D)/e0-$$(basename $$f); done
	ln -sfn ../sims-moduli/family.parquet $(@D)/moduli-family.parquet
	touch $@

comma := ,
empty :=
space := $(empty) $(empty)
$(P)/graphs-family.parquet: $(P)/sims-e0/family.parquet $(BIN)/graphify
	$(BIN)/graphify --objects $(P)/objects/family.parquet --grasps $(P)/grasps/family.parquet --sims $< --seed $(SEED) $(PAPER_GRAPHIFY_FLAGS) -o $@
$(P)/graphs-moduli.parquet: $(P)/sims-moduli/family.parquet $(BIN)/graphify
	$(BIN)/graphify --objects $(P)/objects/family.parquet --grasps $(P)/grasps/family.parquet --sims $< --seed $(SEED) $(PAPER_GRAPHIFY_FLAGS) -o $@
$(P)/graphs-e0.parquet: $(SIMS_E0) $(BIN)/graphify
	$(BIN)/graphify --objects $(P)/objects --grasps $(P)/grasps --sims $(P)/sims-e0 --seed $(SEED) $(PAPER_GRAPHIFY_FLAGS) \
	  --test-objects $(subst $(space),$(comma),$(REAL_IDS)) -o $@

# One model per level: (graphs, split column).
define level
$(P)/$(1)/model/config.json: $(P)/$(2) $(BIN)/train
	rm -rf $(P)/$(1)/model
	$(BIN)/train -i $(P)/$(2) --model-dir $(P)/$(1)/model --split-column $(3) $(TRAIN_ARGS) \
	  --epochs $(if $(filter modulus,$(1)),$(PAPER_MODULUS_EPOCHS),$(PAPER_EPOCHS)) $(4)
$(P)/$(1)/preds.parquet: $(P)/$(1)/model/config.json $(BIN)/predict
	$(BIN)/predict --model-dir $(P)/$(1)/model -i $(P)/$(2) --split-column $(3) --split test -o $$@
endef
$(eval $(call level,grasp,graphs-family.parquet,split_grasp,))
$(eval $(call level,modulus,graphs-moduli.parquet,split_modulus,))
$(eval $(call level,object,graphs-family.parquet,split_object,))
$(eval $(call level,real,graphs-e0.parquet,split_object,))

$(P)/table1.md: $(foreach l,grasp modulus object real,$(P)/$(l)/preds.parquet) $(P)/truth/.done $(GRASPS) $(BIN)/evaluate
	$(BIN)/evaluate --truth $(P)/truth --objects $(P)/objects --grasps $(P)/grasps \
	  --preds $(P)/grasp/preds.parquet --level split_grasp \
	  --preds $(P)/modulus/preds.parquet --level split_modulus \
	  --preds $(P)/object/preds.parquet --level split_object \
	  --preds $(P)/real/preds.parquet --level split_real \
	  -o $(P)/table1-metrics.parquet --markdown $@.tmp --plots $(P)/plots && mv $@.tmp $@

# Table II: the primitives nearest the test shapes by Chamfer distance, in groups (group1 the
# nearest PAPER_GROUP_SIZE, then the next, ...; `all` is their union); one model per group on the
# unseen-real-object split, trained on that group's objects only, scored on the test shapes.
TABLE2_SETS := $(foreach g,$(shell seq 1 $(PAPER_GROUPS)),group$(g)) all
$(P)/groups.txt: $(OBJECTS) $(BIN)/evaluate
	$(BIN)/evaluate groups -i $(P)/objects --test-objects $(subst $(space),$(comma),$(REAL_IDS)) \
	  --groups $(PAPER_GROUPS) --size $(PAPER_GROUP_SIZE) --seed $(SEED) -o $@
define group
$(P)/table2/$(1)/model/config.json: $(P)/graphs-e0.parquet $(P)/groups.txt $(BIN)/train
	rm -rf $(P)/table2/$(1)/model
	$(BIN)/train -i $(P)/graphs-e0.parquet --model-dir $(P)/table2/$(1)/model --split-column split_object \
	  --train-objects $$$$(sed -n 's/^$(1) //p' $(P)/groups.txt) $(TRAIN_ARGS) --epochs $(PAPER_EPOCHS)
$(P)/table2/$(1)/preds.parquet: $(P)/table2/$(1)/model/config.json $(BIN)/predict
	$(BIN)/predict --model-dir $(P)/table2/$(1)/model -i $(P)/graphs-e0.parquet --split-column split_object --split test -o $$@
endef
$(foreach g,$(TABLE2_SETS),$(eval $(call group,$(g))))
$(P)/table2.md: $(foreach g,$(TABLE2_SETS),$(P)/table2/$(g)/preds.parquet) $(P)/truth/.done $(BIN)/evaluate
	$(BIN)/evaluate --truth $(P)/truth --objects $(P)/objects \
	  $(foreach g,$(TABLE2_SETS),--preds $(P)/table2/$(g)/preds.parquet --level $(g) --train-objects $$(sed -n 's/^$(g) //p' $(P)/groups.txt)) \
	  -o $(P)/table2-metrics.parquet --markdown $@.tmp && mv $@.tmp $@

# Table III: the ablations as network options, each trained on the grasp split.
$(P)/ablations/%.json:
	mkdir -p $(@D)
	case $* in \
	  v1-deformation-only) echo '{"heads": "displacement_only"}' ;; \
	  v2-stress-only) echo '{"heads": "stress_only"}' ;; \
	  v3-force-not-distributed) echo '{"features": {"force_placement": "contact_edges", "force_per_contact_edge": false, "log_modulus": false}}' ;; \
	  v4-force-on-all-nodes) echo '{"features": {"force_placement": "all_nodes", "force_per_contact_edge": false, "log_modulus": false}}' ;; \
	esac > $@
ABLATIONS := v1-deformation-only v2-stress-only v3-force-not-distributed v4-force-on-all-nodes
$(foreach v,$(ABLATIONS),$(eval $(call level,ablations/$(v),graphs-family.parquet,split_grasp,--config $(P)/ablations/$(v).json)))
$(foreach v,$(ABLATIONS),$(eval $(P)/ablations/$(v)/model/config.json: $(P)/ablations/$(v).json))

$(P)/table3.md: $(P)/grasp/preds.parquet $(foreach v,$(ABLATIONS),$(P)/ablations/$(v)/preds.parquet) $(P)/truth/.done $(BIN)/evaluate
	$(BIN)/evaluate --truth $(P)/truth --objects $(P)/objects --chamfer-samples 0 \
	  --preds $(P)/grasp/preds.parquet --level baseline \
	  $(foreach v,$(ABLATIONS),--preds $(P)/ablations/$(v)/preds.parquet --level $(v)) \
	  -o $(P)/table3-metrics.parquet --markdown $@.tmp && mv $@.tmp $@

# Grasp planning on a held-out real object with the object-level model, checked in femsim:
# ground-truth Q of all candidates, low, low refined, high, high refined, the planner metric, and
# the same metric for the candidates ranked by antipodal width (a baseline without a model).
PAPER_PLAN_OBJECT ?= $(firstword $(REAL_IDS))
$(P)/planning/refined.parquet: $(P)/real/model/config.json $(P)/grasps/real-$(PAPER_PLAN_OBJECT).parquet $(BIN)/refine
	mkdir -p $(@D)
	$(BIN)/refine --model-dir $(P)/real/model --objects $(P)/objects/real-$(PAPER_PLAN_OBJECT).parquet \
	  --grasps $(P)/grasps/real-$(PAPER_PLAN_OBJECT).parquet --youngs-modulus $(PAPER_E0) \
	  --objective mean-deformation --select $(PAPER_SELECT) --steps $(PAPER_STEPS) --seed $(SEED) \
	  $(PAPER_REFINE_FLAGS) -o $@
$(P)/planning/sims.parquet: $(P)/planning/refined.parquet $(BIN)/femsim
	$(BIN)/femsim --objects $(P)/objects/real-$(PAPER_PLAN_OBJECT).parquet --grasps $< --youngs $(PAPER_E0) $(PAPER_FEMSIM_FLAGS) -o $@
$(P)/planning/table.md: $(P)/planning/sims.parquet $(P)/sims-e0/real-$(PAPER_PLAN_OBJECT).parquet
	$(BIN)/evaluate planning --truth $(P)/sims-e0/real-$(PAPER_PLAN_OBJECT).parquet \
	  --refined $(P)/planning/refined.parquet --refined-truth $< --objective mean-deformation \
	  --grasps $(P)/grasps/real-$(PAPER_PLAN_OBJECT).parquet --plot $(P)/planning/boxplot.png > $@.tmp && mv $@.tmp $@
