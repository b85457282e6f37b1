# Beamtune: one image for the API, the workers, the scheduler and the one-shot migration.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 OMP_NUM_THREADS=1
WORKDIR /app
COPY pyproject.toml constraints.txt README.md ./
COPY machine_interface ./machine_interface
COPY agents ./agents
COPY service ./service
COPY benchmarks ./benchmarks
COPY beamtune_cli ./beamtune_cli
COPY migrations ./migrations
COPY data ./data
# A non-editable install: the code, the web page and the Alembic migrations (the `migrations` package) all
# come from site-packages, not from /app; tests/test_packaging.py builds and runs the same install.
RUN pip install --extra-index-url https://download.pytorch.org/whl/cpu -c constraints.txt . \
 && useradd --create-home --uid 1000 beamtune
USER beamtune
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=5s --retries=5 \
  CMD python -c "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/health').status != 200)"
CMD ["beamtune", "--log-json", "serve", "--host", "0.0.0.0", "--port", "8000"]
