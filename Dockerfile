# Demo image: docker build -t davinci-supervisor . && docker run -p 8080:8080 davinci-supervisor
FROM python:3.11-slim
# The same Debian packages as scripts/setup.sh installs for the app.
RUN apt-get update -qq \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
      libgl1 libgomp1 libusb-1.0-0 \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/app
COPY . .
RUN python -m venv .venv \
 && .venv/bin/python -m pip install -q --upgrade pip \
 && .venv/bin/python -m pip install -q .
EXPOSE 8080
CMD [".venv/bin/python", "-m", "app", "serve", "--host", "0.0.0.0", "--port", "8080"]
