# Sourced by the Dockerfile's install steps: the package-index settings given as build secrets
# (never written into the image). pip_conf: a pip configuration file; pip_ca: a CA bundle.
if [ -s /run/secrets/pip_conf ]; then export PIP_CONFIG_FILE=/run/secrets/pip_conf; fi
if [ -s /run/secrets/pip_ca ]; then export PIP_CERT=/run/secrets/pip_ca; fi
