// scara_servo.ino — reference firmware for the gazeserve SCARA servo board (Arduino Uno/Nano).
//
// Speaks the line protocol documented in drivers/scara_protocol.py, byte for byte:
//
//   frame   = '$' payload '*' CK '\n'      CK = XOR of the payload bytes, two upper-case hex digits
//   payload = <seq> ' ' <verb> [' ' arg]*  seq 0..65535 (0 in unsolicited board messages)
//
//   host -> board:  A s1 s2 (attach at angles)  M s1 s2 (move)  D (detach)  S (status)
//                   K (keep-alive)  W ms (deadman interval, 50..5000)
//   board -> host:  OK | ST att s1 s2 deadman_ms errs | ER RANGE|NOTATT|BADARG
//                   0 EV BOOT | 0 EV DEADMAN   (unknown verbs and bad frames: counted, no reply)
//
// Angles are servo degrees 0.0..180.0 (one decimal), written as microseconds for 0.1 deg
// resolution. The servos are only powered (attached) between A and D. The deadman: any valid
// frame feeds it; attached and silent for longer than the interval -> detach, "EV DEADMAN".
// Opening the port resets an Uno (DTR), so every connection starts detached with "EV BOOT".
//
// Wiring: shoulder servo signal on pin 9, elbow on pin 10, servo power from a separate 5 V supply
// with a common ground. 115200 baud.

#include <Servo.h>

static const uint8_t PIN_SHOULDER = 9;
static const uint8_t PIN_ELBOW = 10;
static const long BAUD = 115200;
static const uint8_t MAX_FRAME = 64;
static const int SERVO_MIN_US = 544;   // Servo library defaults for 0 and 180 degrees
static const int SERVO_MAX_US = 2400;

Servo servos[2];
const uint8_t pins[2] = {PIN_SHOULDER, PIN_ELBOW};
float angles[2] = {90.0, 90.0};
bool attached = false;
unsigned long deadmanMs = 300;
unsigned long lastRx = 0;
unsigned int badFrames = 0;

char buf[MAX_FRAME];
uint8_t len = 0;
bool inFrame = false;

static uint8_t xorOf(const char *s, uint8_t n) {
  uint8_t ck = 0;
  for (uint8_t i = 0; i < n; i++) ck ^= (uint8_t)s[i];
  return ck;
}

static void sendPayload(const char *payload) {
  uint8_t n = strlen(payload);
  uint8_t ck = xorOf(payload, n);
  Serial.write('$');
  Serial.write((const uint8_t *)payload, n);
  Serial.write('*');
  const char hex[] = "0123456789ABCDEF";
  Serial.write(hex[ck >> 4]);
  Serial.write(hex[ck & 0x0F]);
  Serial.write('\n');
}

static void reply(unsigned int seq, const char *rest) {
  char out[MAX_FRAME];
  snprintf(out, sizeof(out), "%u %s", seq, rest);
  sendPayload(out);
}

static int toMicros(float deg) {
  return SERVO_MIN_US + (int)((deg / 180.0) * (SERVO_MAX_US - SERVO_MIN_US) + 0.5);
}

static void writeAngles() {
  for (uint8_t i = 0; i < 2; i++) servos[i].writeMicroseconds(toMicros(angles[i]));
}

static void detachAll() {
  for (uint8_t i = 0; i < 2; i++) servos[i].detach();
  attached = false;
}

// Parses "<a> <b>" angles; false when not numbers or outside 0..180.
static bool parseAngles(char *args, float *a, float *b) {
  char *end1;
  char *end2;
  double v1 = strtod(args, &end1);
  if (end1 == args || *end1 != ' ') return false;
  double v2 = strtod(end1 + 1, &end2);
  if (end2 == end1 + 1 || *end2 != '\0') return false;
  if (v1 < 0.0 || v1 > 180.0 || v2 < 0.0 || v2 > 180.0) return false;
  *a = (float)v1;
  *b = (float)v2;
  return true;
}

static void handle(char *payload) {
  // payload: "<seq> <verb>[ args]"
  char *sp = strchr(payload, ' ');
  if (sp == NULL) { badFrames++; return; }
  *sp = '\0';
  for (char *p = payload; *p; p++) if (*p < '0' || *p > '9') { badFrames++; return; }
  long seqL = atol(payload);
  if (seqL > 65535) { badFrames++; return; }
  unsigned int seq = (unsigned int)seqL;
  char *verb = sp + 1;
  char *args = strchr(verb, ' ');
  if (args != NULL) { *args = '\0'; args++; }
  lastRx = millis();  // a valid frame feeds the deadman

  if (strcmp(verb, "A") == 0 || strcmp(verb, "M") == 0) {
    float a, b;
    if (args == NULL || !parseAngles(args, &a, &b)) { reply(seq, "ER RANGE"); return; }
    if (verb[0] == 'M' && !attached) { reply(seq, "ER NOTATT"); return; }
    angles[0] = a;
    angles[1] = b;
    if (verb[0] == 'A') {
      // Write the pulse width before attaching so the servo powers up holding this angle.
      writeAngles();
      for (uint8_t i = 0; i < 2; i++) servos[i].attach(pins[i], SERVO_MIN_US, SERVO_MAX_US);
      attached = true;
    }
    writeAngles();
    reply(seq, "OK");
  } else if (strcmp(verb, "D") == 0 && args == NULL) {
    detachAll();
    reply(seq, "OK");
  } else if (strcmp(verb, "S") == 0 && args == NULL) {
    char rest[48];
    char a0[8], a1[8];
    dtostrf(angles[0], 1, 1, a0);
    dtostrf(angles[1], 1, 1, a1);
    snprintf(rest, sizeof(rest), "ST %d %s %s %lu %u", attached ? 1 : 0, a0, a1, deadmanMs, badFrames);
    reply(seq, rest);
  } else if (strcmp(verb, "K") == 0 && args == NULL) {
    reply(seq, "OK");
  } else if (strcmp(verb, "W") == 0 && args != NULL) {
    long ms = atol(args);
    if (ms < 50 || ms > 5000) { reply(seq, "ER BADARG"); return; }
    deadmanMs = (unsigned long)ms;
    reply(seq, "OK");
  } else {
    badFrames++;  // unknown verb or wrong argument count: counted, not answered (as the host parser does)
  }
}

static void finishFrame() {
  // buf holds "<payload>*CK" (without '$' and '\n').
  if (len > 0 && buf[len - 1] == '\r') len--;
  if (len < 4 || buf[len - 3] != '*') { badFrames++; return; }
  char ckText[3] = {buf[len - 2], buf[len - 1], '\0'};
  char *end;
  long ck = strtol(ckText, &end, 16);
  if (*end != '\0') { badFrames++; return; }
  uint8_t n = len - 3;
  if ((uint8_t)ck != xorOf(buf, n)) { badFrames++; return; }
  buf[n] = '\0';
  handle(buf);
}

void setup() {
  Serial.begin(BAUD);
  detachAll();
  lastRx = millis();
  reply(0, "EV BOOT");
}

void loop() {
  while (Serial.available() > 0) {
    char c = (char)Serial.read();
    if (!inFrame) {
      if (c == '$') { inFrame = true; len = 0; }
      continue;  // noise between frames is skipped
    }
    if (c == '$') { badFrames++; len = 0; continue; }  // interrupted frame: start over
    if (c == '\n') { inFrame = false; finishFrame(); continue; }
    if (len >= MAX_FRAME - 3) { badFrames++; inFrame = false; continue; }  // overlong
    buf[len++] = c;
  }
  if (attached && millis() - lastRx > deadmanMs) {
    detachAll();
    reply(0, "EV DEADMAN");
  }
}
