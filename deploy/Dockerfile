# One image for the API and every stage worker; docker-compose.yml picks the command.
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md ./
COPY scripts ./scripts
COPY shared ./shared
COPY services ./services
COPY api-spec ./api-spec
RUN SITCOMS3D_VENV=/opt/venv bash scripts/setup.sh
ENV PATH=/opt/venv/bin:$PATH
