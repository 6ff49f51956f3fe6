# gripforce CAD: STL files and headless preview PNGs (OpenSCAD 2021 + Xvfb).
#   make -C cad            # = all: build/tweezers.stl build/stand.stl + previews
#   make -C cad stl        # only the STL files
#   make -C cad docs-img   # refresh the committed previews in docs/img/
#   make -C cad PRESET=wide                         # a parameter set of tweezers.json
#   make -C cad OPENSCAD_FLAGS='-D grip_width=24'   # any parameter, for both parts
# A PNG export without an X display "succeeds" with a 0-byte file: every PNG is
# checked and the build fails if one is empty.

OPENSCAD       ?= openscad
XVFB_RUN       ?= xvfb-run -a -s "-screen 0 1280x1024x24"
OPENSCAD_FLAGS ?=
# PRESET=<name>: a parameter set of tweezers.json for both parts, built into build/<name>/
PRESET         ?=
BUILD          := build$(if $(PRESET),/$(PRESET))
IMG_SIZE       ?= 900,650
PRESET_FLAGS   := $(if $(PRESET),-p tweezers.json -P $(PRESET))
# --hardwarnings: any OpenSCAD warning (e.g. an undefined variable) fails the build.
# (A misspelled -D name is NOT a warning: OpenSCAD ignores it. Check the result.)
SCAD           := $(OPENSCAD) --hardwarnings $(PRESET_FLAGS) $(OPENSCAD_FLAGS)

STLS := $(BUILD)/tweezers.stl $(BUILD)/stand.stl
PNGS := $(BUILD)/tweezers.png $(BUILD)/tweezers-bottom.png $(BUILD)/stand.png $(BUILD)/assembly.png \
        $(BUILD)/camera-view.png
# What the camera sees: eye at the camera screw on the optical axis, looking at the marker
# (eye x,y,z, centre x,y,z for the default pose: axis at deck_h + lens_axis_height = 54 mm,
# marker at tool_distance = 150 mm; adjust when you change the pose)
CAMERA_VIEW ?= 0,0,54,150,0,54

.PHONY: all stl png docs-img clean check-preset

all: stl png

stl: $(STLS)

png: $(BUILD)/.previews

$(BUILD): | check-preset
	mkdir -p $@

# OpenSCAD renders the defaults when -P names no set: refuse unknown names
check-preset:
	@if [ -n "$(PRESET)" ] && ! grep -q '"$(PRESET)"[[:space:]]*:' tweezers.json; then \
	  echo "error: no parameter set '$(PRESET)' in tweezers.json" >&2; exit 1; fi

$(BUILD)/tweezers.stl: tweezers.scad tweezers.json | $(BUILD)
	$(SCAD) -q -o $@ tweezers.scad

$(BUILD)/stand.stl: stand.scad tweezers.scad tweezers.json | $(BUILD)
	$(SCAD) -q -o $@ stand.scad

# All previews in one X server (parallel xvfb-run -a can race for a display number).
# camera = translate x,y,z, rotate x,y,z, distance
$(BUILD)/.previews: tweezers.scad stand.scad tweezers.json | $(BUILD)
	rm -f $(PNGS)
	$(XVFB_RUN) sh -ec '\
	  $(SCAD) -q --imgsize=$(IMG_SIZE) --colorscheme=Tomorrow --projection=p --autocenter --viewall \
	    -D show_hardware=true --camera=0,0,0,55,0,35,0 -o $(BUILD)/tweezers.png tweezers.scad; \
	  $(SCAD) -q --imgsize=$(IMG_SIZE) --colorscheme=Tomorrow --projection=p --autocenter --viewall \
	    --camera=0,0,0,235,0,150,0 -o $(BUILD)/tweezers-bottom.png tweezers.scad; \
	  $(SCAD) -q --imgsize=$(IMG_SIZE) --colorscheme=Tomorrow --projection=p --autocenter --viewall \
	    --camera=0,0,0,60,0,215,0 -o $(BUILD)/stand.png stand.scad; \
	  $(SCAD) -q --imgsize=$(IMG_SIZE) --colorscheme=Tomorrow --projection=p --autocenter --viewall \
	    -D show_tool=true -D show_hardware=true --camera=0,0,0,70,0,215,0 -o $(BUILD)/assembly.png stand.scad; \
	  $(SCAD) -q --imgsize=$(IMG_SIZE) --colorscheme=Tomorrow --projection=p \
	    -D show_tool=true -D show_hardware=true -D show_camera=false \
	    --camera=$(CAMERA_VIEW) -o $(BUILD)/camera-view.png stand.scad'
	@for f in $(PNGS); do \
	  if [ ! -s $$f ]; then echo "error: $$f is missing or empty (no X display? is xvfb installed?)" >&2; exit 1; fi; \
	done
	touch $@

# Small copies for the documentation (committed; keep each < 200 KB)
docs-img: png
	mkdir -p ../docs/img
	for f in $(PNGS); do \
	  cp $$f ../docs/img/cad-$$(basename $$f); \
	  size=$$(stat -c %s ../docs/img/cad-$$(basename $$f)); \
	  if [ $$size -gt 204800 ]; then echo "error: $$f is $$size bytes (> 200 KB)" >&2; exit 1; fi; \
	done

clean:
	rm -rf build
