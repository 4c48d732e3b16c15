# Quick start: `make up` (set-up, release build, the main job) and `make test` (set-up, whole suite).
CARGO ?= cargo
TASK ?= Hopper

.PHONY: up test setup test-setup build dist install image wheel lint bench fixtures clean

setup:
	scripts/setup.sh

test-setup:
	scripts/setup.sh --test

build: setup
	$(CARGO) build --release --workspace --bins

# A release that runs on any Linux x86-64 (glibc 2.28+) from any path: bin/, lib/, share/ppo-iox/
# (docs/DEPLOY.md). `make install PREFIX=/opt/ppo-iox` lays out the same tree there.
PREFIX ?= /opt/ppo-iox
dist: build
	scripts/dist.sh

install: build
	scripts/dist.sh --prefix $(PREFIX)

# An OCI image of the release, from scratch (no base image to pull), entrypoint orchestrator.
image: dist
	scripts/image.sh

# The Python package (docs/PYTHON.md): dist/ppo_iox-*.whl, abi3 for CPython 3.9+, libmujoco inside.
wheel: setup
	scripts/wheel.sh

# The main job: PPO with a learner and two actor processes; writes runs/<task>-s<seed>-<time>/.
up: build
	target/release/orchestrator up --actors 2 --task $(TASK)

# Integration tests spawn the real binaries, so build them first.
test: test-setup
	$(CARGO) build --workspace --bins
	$(CARGO) test --workspace

lint: setup
	$(CARGO) fmt --all --check
	$(CARGO) clippy --workspace --all-targets -- -D warnings

bench: build
	target/release/learner bench
	target/release/orchestrator bench --config configs/default.toml
	for t in $$(target/release/actor tasks --names) examples/tasks/*.toml; do \
		target/release/actor bench --task $$t --steps 20000 || exit 1; done

# Re-records tests/fixtures/gymnasium/ with the real Gymnasium, tests/fixtures/dm_control/ with
# dm_control's own suite tasks, tests/fixtures/ppo/ with the numpy reference of one PPO update,
# and tests/fixtures/sb3/ with Stable-Baselines3's own update (torch: a large download), each in
# a throwaway venv.
fixtures:
	tests/gymnasium/make_fixtures.sh
	tests/dm_control/make_fixtures.sh
	tests/reference/make_fixture.sh
	tests/sb3/make_fixture.sh

clean:
	$(CARGO) clean
	rm -rf third_party
