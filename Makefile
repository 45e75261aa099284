# srf: two commands on a fresh machine (Python 3.11 and make):
#   make demo   create the environment, acquire + build the demo doll, render its clip into out/demo/
#   make test   same environment, run the test suite
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test env clean

env: $(STAMP)

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test,mitsuba]'
	touch $@

demo: $(STAMP)
	@mkdir -p out/demo
	@if [ -d out/demo/doll.srf ]; then echo "using cached out/demo/doll.srf"; \
	 else $(BIN)/srf acquire --scene doll --preset demo -o out/demo/doll.srf; fi
	$(BIN)/srf build out/demo/doll.srf
	$(BIN)/srf info out/demo/doll.srf
	$(BIN)/srf sheet out/demo/doll.srf -o out/demo/reflectance_sheet.png
	$(BIN)/srf render out/demo/doll.srf -o out/demo/relit.png --size 512x512 \
	  --camera orbit:az=35,el=18,dist=3.2 --light point:pos=1.6,-1.2,1.4:rgb=9,7,5 \
	  --light point:pos=-1.4,1.6,0.8:rgb=2,3,7 --light point:pos=0.2,1.5,-0.6:rgb=3,1,2 --stats
	$(BIN)/srf render out/demo/doll.srf -o out/demo/relit_studio.exr --size 512x512 \
	  --camera orbit:az=200,el=15,dist=3.2 --env studio
	$(BIN)/srf animate examples/demo.toml -o out/demo
	@echo "demo: out/demo/demo.mp4 (video), out/demo/contact_sheet.png (its frames)," \
	  "out/demo/relit.png, out/demo/relit_studio.exr, out/demo/reflectance_sheet.png"

test: $(STAMP)
	$(BIN)/python -m pytest -q

clean:
	rm -rf out .cache .pytest_cache
