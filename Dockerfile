# VLP Hub service image (CPU only; no torch: the service runs exported models only).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /srv/vlp
COPY pyproject.toml README.md alembic.ini ./
COPY app ./app
COPY migrations ./migrations
COPY web ./web
RUN pip install . && useradd --system --uid 1000 vlp && mkdir -p var && chown vlp var
USER vlp
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --retries=3 \
  CMD python -c "import urllib.request,sys; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2)" || exit 1
CMD ["vlp", "serve", "--host", "0.0.0.0", "--port", "8000", "--no-migrate"]
