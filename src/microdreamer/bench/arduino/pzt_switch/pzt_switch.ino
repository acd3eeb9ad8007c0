// pzt_switch.ino - microdreamer PZT relay switch (protocol version 1).
//
// Routes one function-generator output to one of N_RELAYS piezo transducers through
// a relay module. The host (microdreamer.bench.switch.RelayBoard) switches the
// generator output off before it asks for another relay; this sketch additionally
// switches break-before-make, so two PZTs are never connected together.
//
// Serial protocol: 115200 baud 8N1, ASCII, one command per line terminated by '\n'
// ('\r' is ignored, empty lines are ignored). Replies end with '\n' only.
//
//   host -> board   board -> host                      meaning
//   P<n>            P<n>                               close relay n only (0 = all open),
//                                                      n = 0..N_RELAYS; the ack is the
//                                                      command echoed, sent after the
//                                                      relays switched
//   ?               P<n>                               which relay is closed now
//   I               ID microdreamer-pzt-switch 1 <N>   identify (1 = protocol version)
//   (other)         E <text>                           E bad command,
//                                                      E relay out of range 0..<N>,
//                                                      E line too long
//
// Watchdog: if no valid P or ? command arrived for WATCHDOG_MS while a relay is closed,
// all relays open by themselves (silently: no unsolicited line is sent, which would
// break the host's command/reply pairing; the host finds out with '?'). So a crashed
// host, a pulled USB cable or a frozen training loop cannot leave a PZT connected. The
// host must therefore re-send or query ('?') more often than WATCHDOG_MS.
//
// All relays are open at power-up and after every reset (opening the serial port resets
// most Arduinos; the host waits ~2 s for the boot and flushes its input).

// ---------------------------------------------------------------- configuration
// Digital pins driving relay 1..N (index 0 = relay 1). Change to match your wiring.
const uint8_t RELAY_PINS[] = {2, 3, 4, 5, 6, 7, 8, 9};
const uint8_t N_RELAYS = sizeof(RELAY_PINS) / sizeof(RELAY_PINS[0]);

// Most cheap relay modules (opto-isolated, "low level trigger") close on LOW.
const bool ACTIVE_LOW = true;

// Break-before-make: time for the open contacts to release before the next one closes,
// and for a closed contact to stop bouncing before the ack (relay datasheets: ~5-10 ms).
const unsigned long SETTLE_MS = 20;

// All relays open after this long without a valid P/? command (0 = never).
const unsigned long WATCHDOG_MS = 5000;

const unsigned long BAUD = 115200;
const char BOARD_ID[] = "ID microdreamer-pzt-switch";
const uint8_t PROTOCOL_VERSION = 1;

// ---------------------------------------------------------------- state
const uint8_t LINE_MAX = 16;    // longest accepted command (without the '\n')
char line[LINE_MAX + 1];
uint8_t lineLen = 0;
bool lineOverflow = false;      // discard the rest of an over-long line, then report it

uint8_t current = 0;            // relay closed now (0 = all open)
unsigned long lastCommandMs = 0;

// ---------------------------------------------------------------- relays
void writeRelay(uint8_t index, bool closed) {
  // index is 0-based; ACTIVE_LOW inverts the pin level.
  digitalWrite(RELAY_PINS[index], (closed != ACTIVE_LOW) ? HIGH : LOW);
}

void openAll() {
  for (uint8_t i = 0; i < N_RELAYS; i++) {
    writeRelay(i, false);
  }
  current = 0;
}

void selectRelay(uint8_t n) {
  if (n == current) {
    return;  // already in that state: no needless contact cycle
  }
  if (current != 0) {
    openAll();
    delay(SETTLE_MS);  // break before make
  }
  if (n != 0) {
    writeRelay(n - 1, true);
    delay(SETTLE_MS);  // contact made (and bounced) before the ack lets the host drive it
  }
  current = n;
}

// ---------------------------------------------------------------- replies
void replyRelay() {
  Serial.print('P');
  Serial.print(current);
  Serial.print('\n');
}

void replyError(const char *text) {
  Serial.print("E ");
  Serial.print(text);
  Serial.print('\n');
}

// ---------------------------------------------------------------- commands
void handleLine() {
  if (lineLen == 0) {
    return;  // empty line (e.g. a terminal's "\r\n" leftovers): ignore
  }
  line[lineLen] = '\0';

  if (line[0] == 'P') {
    // P<digits>, at most 3 digits, value 0..N_RELAYS.
    uint8_t digits = lineLen - 1;
    if (digits < 1 || digits > 3) {
      replyError("bad command");
      return;
    }
    unsigned int n = 0;
    for (uint8_t i = 1; i < lineLen; i++) {
      if (line[i] < '0' || line[i] > '9') {
        replyError("bad command");
        return;
      }
      n = n * 10 + (unsigned int)(line[i] - '0');
    }
    if (n > N_RELAYS) {
      Serial.print("E relay out of range 0..");
      Serial.print(N_RELAYS);
      Serial.print('\n');
      return;
    }
    selectRelay((uint8_t)n);
    lastCommandMs = millis();
    replyRelay();  // ack after switching: echoes the command ("P<n>")
    return;
  }
  if (lineLen == 1 && line[0] == '?') {
    lastCommandMs = millis();
    replyRelay();
    return;
  }
  if (lineLen == 1 && line[0] == 'I') {
    Serial.print(BOARD_ID);
    Serial.print(' ');
    Serial.print(PROTOCOL_VERSION);
    Serial.print(' ');
    Serial.print(N_RELAYS);
    Serial.print('\n');
    return;
  }
  replyError("bad command");
}

void readSerial() {
  while (Serial.available() > 0) {
    int c = Serial.read();
    if (c < 0) {
      return;
    }
    if (c == '\r') {
      continue;
    }
    if (c == '\n') {
      if (lineOverflow) {
        replyError("line too long");
      } else {
        handleLine();
      }
      lineLen = 0;
      lineOverflow = false;
      continue;
    }
    if (lineOverflow) {
      continue;  // discard until the end of the over-long line
    }
    if (lineLen >= LINE_MAX) {
      lineOverflow = true;
      continue;
    }
    line[lineLen++] = (char)c;
  }
}

// ---------------------------------------------------------------- main
void setup() {
  // Set the "open" level before enabling the outputs, so no relay clicks at boot.
  for (uint8_t i = 0; i < N_RELAYS; i++) {
    writeRelay(i, false);
    pinMode(RELAY_PINS[i], OUTPUT);
    writeRelay(i, false);
  }
  current = 0;
  Serial.begin(BAUD);
  lastCommandMs = millis();
}

void loop() {
  readSerial();
  if (WATCHDOG_MS > 0 && current != 0 && (millis() - lastCommandMs) > WATCHDOG_MS) {
    openAll();  // silent: the host sees it with '?'
  }
}
