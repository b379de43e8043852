"""``dreamctl demo``: the whole pipeline on the demo data, driven through the services' HTTP APIs."""
