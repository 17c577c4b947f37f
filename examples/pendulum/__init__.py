"""gymnasium's Pendulum, kept upright: the user-side callables of conf/examples/pendulum.yaml."""
