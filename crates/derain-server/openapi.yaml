openapi: 3.1.0
info:
  title: derain-server
  version: 0.1.0
  summary: Derain camera frames and steer on them, on a plain CPU.
  description: |
    `derain-server --model models/derain.onnx` serves the derain pipeline: a camera frame goes in,
    a rain-free frame and two steering-wheel angles come out (steering on the derained frame and,
    for comparison, on the raw frame).

    Frames are PNG or JPEG of any size at least the model's frame size (256 pixels on the short
    side for the shipped models); they are centre-cropped to a square and resized as the model's
    `derain.contract` says (see `GET /models`). RGB, RGBA and grey frames are accepted.

    **Errors.** Every error response has a JSON body
    `{"error": {"code": "...", "message": "..."}}`. Clients branch on `code`; `message` is for
    people. 503 responses carry `Retry-After`.

    | status | code | when |
    |---|---|---|
    | 400 | `corrupt_image` | the bytes look like PNG/JPEG but are corrupt or truncated |
    | 400 | `missing_frame` | an empty body, or a multipart body with no (or an empty) `frame` part |
    | 400 | `unexpected_field` | a multipart part not named `frame` |
    | 400 | `bad_multipart` | a malformed multipart body (no boundary, truncated, ...) |
    | 400 | `bad_body` | the body could not be read (connection error mid-body) |
    | 400 | `bad_query` | an unknown `policy` or `format` on `/stream` |
    | 400 | `invalid_input` | the core refused an input it cannot use |
    | 404 | `not_found` | no such route |
    | 405 | `method_not_allowed` | wrong method for the route |
    | 406 | `not_acceptable` | `Accept` names none of the offered types |
    | 408 | `request_timeout` | the body did not arrive within `--timeout` |
    | 413 | `body_too_large` | the body is over `--max-body` bytes |
    | 413 | `image_too_large` | the image declares more than `--max-pixels` pixels (checked from the header before decoding, so a decompression bomb is refused without allocating) |
    | 413 | `encoded_too_large` | one encoded frame is over the byte limit |
    | 415 | `unsupported_media_type` | a declared content type that is not a frame (e.g. `text/plain`, `image/gif`) |
    | 415 | `unsupported_format` | the bytes are not PNG or JPEG |
    | 422 | `image_too_small` | the short side is smaller than the model's frame size |
    | 426 | `upgrade_required` | `GET /stream` without a WebSocket upgrade |
    | 500 | `inference`, `internal` | the server failed (logged) |
    | 503 | `overloaded` | every worker is busy and the queue (`--queue`) is full |
    | 503 | `processing_timeout` | the frame was not processed within `--timeout` |
    | 503 | `shutting_down` | graceful shutdown has begun |
servers:
  - url: http://127.0.0.1:8080
paths:
  /derain:
    post:
      summary: Derain one frame, or several in order.
      description: |
        **One frame**: the body is the PNG or JPEG file (`Content-Type: image/png`,
        `image/jpeg`, `application/octet-stream`, or none; the format is read from the bytes),
        or `multipart/form-data` with one part named `frame`. The answer, chosen by `Accept`:
        the derained frame as `image/png` (default) or `image/jpeg`, with the angles in headers;
        or `application/json` with the angles, timings and the PNG in base64.

        **Several frames**: `multipart/form-data` with several parts named `frame`. They are
        processed in parallel and streamed back in request order as they finish: as
        `multipart/mixed` (default; one part per frame, angles in part headers; or JPEG parts
        with `Accept: image/jpeg`) or as NDJSON (`Accept: application/x-ndjson` or
        `application/json`; one line per frame). A frame that fails becomes an error part
        (`Content-Type: application/json`, `x-status` header) or an error line
        (`{"frame": i, "status": 415, "error": {...}}`); the others still arrive. The first
        frame is admitted or refused (503) before the response starts; `--timeout` applies to
        each frame from the moment it is queued.
      parameters:
        - in: header
          name: Accept
          schema:
            type: string
            example: image/png
        - in: query
          name: size
          description: |
            `square` (default): the contract's centre square at its size (256×256 for the shipped
            models), what the networks see and return. `full`: the whole frame at its own size,
            each square of its short side derained and the network's correction carried to the
            camera's pixels by a guided filter (`derain_core::full_frame`); the steering angles
            still read the centre square. `full` is refused (400 `bad_query`) for a temporal
            model.
          schema: {type: string, enum: [square, full], default: square}
      requestBody:
        required: true
        content:
          image/png:
            schema: {type: string, format: binary}
          image/jpeg:
            schema: {type: string, format: binary}
          application/octet-stream:
            schema: {type: string, format: binary}
          multipart/form-data:
            schema:
              type: object
              required: [frame]
              properties:
                frame:
                  description: One or more PNG/JPEG frames, all named `frame`.
                  type: array
                  items: {type: string, format: binary}
      responses:
        "200":
          description: The derained frame(s).
          headers:
            X-Steering-Derained-Deg:
              description: Steering-wheel angle in degrees (positive = right) on the derained frame.
              schema: {type: number}
            X-Steering-Raw-Deg:
              description: The same on the raw (rainy) frame, for comparison.
              schema: {type: number}
            X-Window:
              description: |
                Only with a temporal deraining model (`GET /models` shows `frames` > 1): how its
                window was made. `repeated`: a single frame, derained alone (repeated as the whole
                window). In a multi-frame request, whose frames are consecutive frames of one
                stream, each part says `history; frames=N` (N distinct frames of the request in the
                window, fewer at its start) and `; reset=size_changed` where the frame size changed.
              schema: {type: string, example: repeated}
            Server-Timing:
              description: "Milliseconds per stage: queue, decode, preprocess, derain, steer_derained, steer_raw, encode."
              schema: {type: string, example: "queue;dur=0.012, decode;dur=1.2, preprocess;dur=0.9, derain;dur=41.0, steer_derained;dur=1.1, steer_raw;dur=1.0, encode;dur=1.4"}
          content:
            image/png:
              schema: {type: string, format: binary}
            image/jpeg:
              schema: {type: string, format: binary}
            application/json:
              schema: {$ref: "#/components/schemas/FrameResult"}
            application/x-ndjson:
              description: Several frames; one FrameResult or FrameFailure per line, in order.
              schema: {$ref: "#/components/schemas/FrameResult"}
            multipart/mixed:
              description: |
                Several frames; one part per frame in order, each with `content-type`,
                `x-frame` (index from 0), `x-steering-derained-deg`, `x-steering-raw-deg`,
                `server-timing` and `content-length` headers (and `x-window` with a temporal model).
              schema: {type: string, format: binary}
        "400": {$ref: "#/components/responses/Error"}
        "406": {$ref: "#/components/responses/Error"}
        "408": {$ref: "#/components/responses/Error"}
        "413": {$ref: "#/components/responses/Error"}
        "415": {$ref: "#/components/responses/Error"}
        "422": {$ref: "#/components/responses/Error"}
        "503": {$ref: "#/components/responses/Unavailable"}
  /stream:
    get:
      summary: A WebSocket live feed.
      description: |
        Upgrade to a WebSocket, then send each frame as one binary message (PNG or JPEG).
        Frames are numbered from 0 in arrival order. For each processed frame the server sends,
        in frame order, a text message (StreamFrame JSON) followed by one binary message with the
        derained image. A frame that fails gets a text message (StreamFailure JSON) instead; a
        text message from the client gets a StreamFailure without `frame`. The stream stays
        open after errors.

        Several frames of one stream are processed at once (twice the worker count), so one
        stream uses every core. `policy=latest` (default) keeps only the newest frame waiting:
        a frame overtaken by a newer one before it was started is dropped, counted in
        `dropped`, and never answered, so a live feed never falls behind. `policy=all` answers
        every frame and stops reading the socket while its window is full (TCP back-pressure).

        With a temporal deraining model (`GET /models`: `frames` = K > 1) each connection keeps
        its own history: every frame is derained with the K-1 frames before it that were
        derained on this connection (frames `latest` drops never enter it; a frame that fails to
        decode neither), the first frames repeating the connection's first, and a change of frame
        size starting it over. The text message's `window` says what each window held.

        A message over `--max-body` gets a StreamFailure (413 `body_too_large`, without
        `frame`) and the stream closes with code 1009. The server pings a client it is waiting
        on every half `--timeout`; a client from which nothing, not even a pong, has come for
        `--timeout` is closed with code 1008, and the connection of one that takes no message
        for `--timeout` is dropped, so a stalled client does not keep its place among
        `--max-streams`. A
        client's own close is answered with the closing handshake.

        On graceful shutdown the server stops reading, sends the results of frames already
        received and closes with code 1001.
      parameters:
        - in: query
          name: policy
          schema: {type: string, enum: [latest, all], default: latest}
        - in: query
          name: format
          description: Encoding of the derained images sent back.
          schema: {type: string, enum: [png, jpeg], default: png}
        - in: query
          name: size
          description: As for `POST /derain`; `full` sends each derained frame at its own size.
          schema: {type: string, enum: [square, full], default: square}
      responses:
        "101":
          description: Switching to the WebSocket protocol.
        "400": {$ref: "#/components/responses/Error"}
        "426": {$ref: "#/components/responses/Error"}
        "503": {$ref: "#/components/responses/Unavailable"}
  /:
    get:
      summary: The live page (off with `--no-page`).
      description: |
        One HTML page, embedded in the binary, that streams frames from the built-in sample, a
        video file or the webcam over `/stream` and shows the rainy input, the derained output,
        both steering angles, frames/s, latency and dropped frames. `/demo` serves the same page.
        With `--no-page` these routes (and `/demo/sample*`) answer 404 `not_found`.
      responses:
        "200":
          description: The page.
          content:
            text/html: {}
  /demo:
    get:
      summary: The live page (same as `/`).
      responses:
        "200":
          description: The page.
          content:
            text/html: {}
  /demo/sample.json:
    get:
      summary: The built-in sample clip (a heavy-rain drive through the held-out test town).
      responses:
        "200":
          description: The frames' URLs and the rate to play them at.
          content:
            application/json:
              schema:
                type: object
                properties:
                  fps: {type: integer}
                  frames: {type: array, items: {type: string}}
                  source: {type: string}
  /demo/sample/{name}:
    get:
      summary: One frame of the sample, `N.jpg` for N in 0..frames-1.
      parameters:
        - {name: name, in: path, required: true, schema: {type: string}}
      responses:
        "200":
          description: A 384x288 JPEG frame.
          content:
            image/jpeg: {}
        "404":
          description: No such frame.
  /healthz:
    get:
      summary: Liveness (the process answers).
      responses:
        "200":
          description: Alive.
          content:
            application/json:
              schema:
                type: object
                properties: {status: {type: string, const: ok}}
  /readyz:
    get:
      summary: Readiness (models loaded, not shutting down).
      description: The server only listens once its models are loaded, so this is 200 until shutdown begins.
      responses:
        "200":
          description: Ready.
          content:
            application/json:
              schema:
                type: object
                properties:
                  status: {type: string, const: ready}
                  workers: {type: integer}
                  queue_capacity: {type: integer}
                  queue_depth: {type: integer}
        "503": {$ref: "#/components/responses/Unavailable"}
  /metrics:
    get:
      summary: Prometheus metrics (text exposition format 0.0.4).
      description: |
        `derain_http_requests_total{route,method,status}`,
        `derain_http_request_duration_seconds{route}` (histogram),
        `derain_frame_stage_seconds{stage}` (histogram; stages queue, decode, preprocess, derain,
        steer_derained, steer_raw, encode, and inference for the core's whole run),
        `derain_queue_depth`, `derain_queue_rejected_total`, `derain_stream_frames_total`,
        `derain_stream_dropped_frames_total`, `derain_streams_active`.
      responses:
        "200":
          description: The metrics.
          content:
            text/plain:
              schema: {type: string}
  /models:
    get:
      summary: The loaded models, their input sizes, contracts and provenance.
      responses:
        "200":
          description: Both models.
          content:
            application/json:
              schema:
                type: object
                properties:
                  derain: {$ref: "#/components/schemas/ModelInfo"}
                  steering: {$ref: "#/components/schemas/ModelInfo"}
                  frames:
                    type: integer
                    description: Consecutive frames the deraining model reads (1; K for a temporal model).
                    example: 1
components:
  responses:
    Error:
      description: The request was refused; see the error table above.
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
    Unavailable:
      description: Overloaded, timed out, or shutting down; retry after `Retry-After` seconds.
      headers:
        Retry-After:
          schema: {type: integer, example: 1}
      content:
        application/json:
          schema: {$ref: "#/components/schemas/Error"}
  schemas:
    Error:
      type: object
      required: [error]
      properties:
        error:
          type: object
          required: [code, message]
          properties:
            code: {type: string, example: image_too_large}
            message: {type: string, example: "image of 100000x100000 (10000000000 pixels) exceeds the limit of 36000000 pixels"}
    Timings:
      description: Milliseconds per stage.
      type: object
      properties:
        queue: {type: number}
        decode: {type: number}
        preprocess: {type: number}
        derain: {type: number}
        steer_derained: {type: number}
        steer_raw: {type: number}
        encode: {type: number}
    FrameResult:
      type: object
      properties:
        frame: {type: integer, description: Index of the frame in the request, from 0.}
        steering_derained_deg: {type: number}
        steering_raw_deg: {type: number}
        width: {type: integer}
        height: {type: integer}
        timings_ms: {$ref: "#/components/schemas/Timings"}
        window: {$ref: "#/components/schemas/Window"}
        image:
          type: object
          properties:
            content_type: {type: string, example: image/png}
            base64: {type: string}
    FrameFailure:
      type: object
      properties:
        frame: {type: integer}
        status: {type: integer, example: 415}
        error: {$ref: "#/components/schemas/Error/properties/error"}
    StreamFrame:
      type: object
      properties:
        frame: {type: integer}
        steering_derained_deg: {type: number}
        steering_raw_deg: {type: number}
        latency_ms: {type: number, description: From the frame's arrival to its result being sent.}
        dropped: {type: integer, description: Frames this stream has dropped so far.}
        timings_ms: {$ref: "#/components/schemas/Timings"}
        window: {$ref: "#/components/schemas/Window"}
    Window:
      description: Only with a temporal deraining model; absent otherwise.
      type: object
      properties:
        kind: {type: string, enum: [repeated, history]}
        frames: {type: integer, description: "history: distinct frames of the stream in the window."}
        reset: {type: string, nullable: true, enum: [size_changed, out_of_order], description: "history: why the stream started over at this frame."}
    StreamFailure:
      type: object
      properties:
        frame: {type: integer}
        status: {type: integer}
        dropped: {type: integer}
        error: {$ref: "#/components/schemas/Error/properties/error"}
    ModelInfo:
      type: object
      properties:
        name: {type: string, example: derain}
        path: {type: string}
        kind: {type: string, enum: [derain, steering]}
        input_name: {type: string}
        input_shape: {type: array, items: {type: integer}, example: [1, 3, 256, 256]}
        output_name: {type: string}
        output_shape: {type: array, items: {type: integer}}
        contract: {type: object, description: "The model's derain.contract (docs/contract.md)."}
        provenance: {description: "The model's derain.provenance, as stored."}
