# Scale-out layout: API replicas and job workers share PostgreSQL and an S3-compatible store.
#   docker compose -f docker/compose.yaml up --build
services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_PASSWORD: ofvl
      POSTGRES_DB: ofvl
    volumes: [pgdata:/var/lib/postgresql/data]
  s3:
    image: minio/minio
    command: server /data
    environment:
      MINIO_ROOT_USER: ofvl
      MINIO_ROOT_PASSWORD: ofvl-secret
    volumes: [s3data:/data]
  api:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["serve", "--addr", "0.0.0.0:8080", "--workers", "0"]
    environment: &backends
      OFVL_DATABASE_URL: postgres://postgres:ofvl@postgres:5432/ofvl
      OFVL_BLOB_URL: s3://ofvl-blobs
      AWS_ENDPOINT: http://s3:9000
      AWS_ACCESS_KEY_ID: ofvl
      AWS_SECRET_ACCESS_KEY: ofvl-secret
      AWS_ALLOW_HTTP: "true"
      OFVL_TOKEN: change-me
    ports: ["8080:8080"]
    depends_on: [postgres, s3]
  worker:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["worker"]
    environment: *backends
    depends_on: [postgres, s3]
    deploy: { replicas: 2 }
volumes:
  pgdata: {}
  s3data: {}
