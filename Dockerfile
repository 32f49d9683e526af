# One image for every swarm service (plant, agents, ground station, recorder).
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY swarm ./swarm
COPY agent_proc ./agent_proc
COPY ground_station ./ground_station
COPY sitl_plant ./sitl_plant
COPY bench ./bench
COPY scenarios ./scenarios
RUN pip install --no-cache-dir -e .
ENV PYTHONUNBUFFERED=1
